"""CT-NeRF in one module, top to bottom in the order of the notebooks.

    1 geometry      se(3) updates, pinhole projection pi / back-projection pi^-1, rays,
                    Sim(3) alignment and pose errors                      (notebook 01)
    2 rendering     positional encoding with coarse-to-fine weights, the MLP field and a fast
                    tri-plane field, inverse-depth sampling, volume rendering of rgb, z-depth
                    and opacity, the photometric loss                      (notebook 02)
    3 reprojection  sparse correspondence selection (N_m, t_m, N_s) and the reprojection
                    loss of eq. 9; beyond the paper, multi-view tracks, triangulation and a
                    sparse bundle-adjustment loss                          (notebook 03)
    4 optimisation  init, tracking, window BA, global BA, post             (notebooks 04, 05)
    5 evaluation    image metrics                                          (notebook 06)

Conventions: camera-to-world 4x4 ``c2w`` in OpenCV camera axes (x right, y down,
z forward), pixel centres at +0.5, a pinhole ``K`` [3,3] per frame (``Ks`` [N,3,3]; every function that
takes a ``K`` also takes one per point, [M,3,3]).  Rays are parametrised by
z-depth: a ray direction has camera-z component 1, so the ray parameter *is* the depth
along the optical axis and pi^-1(q, P, K, z(q)) is the rendered surface point.
"""
from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from data_tools.scene import w2c_to_c2w  # OpenCV world-to-camera -> c2w, the one conversion

# =============================================================================================
# 1  Geometry
# =============================================================================================


def skew(w: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix.  w [..., 3] -> [..., 3, 3]."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([torch.stack([z, -w[..., 2], w[..., 1]], -1),
                        torch.stack([w[..., 2], z, -w[..., 0]], -1),
                        torch.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _taylor_coeffs(theta2: torch.Tensor):
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, exact and differentiable near 0."""
    small = theta2 < 1e-6
    t2 = torch.where(small, torch.ones_like(theta2), theta2)  # a safe value for the large branch
    t = torch.sqrt(t2)
    A = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(t) / t)
    B = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(t)) / t2)
    C = torch.where(small, 1 / 6 - theta2 / 120 + theta2**2 / 5040, (t - torch.sin(t)) / (t2 * t))
    return A, B, C


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation vector -> rotation matrix (Rodrigues).  w [..., 3] -> [..., 3, 3]."""
    W = skew(w)
    A, B, _ = _taylor_coeffs((w * w).sum(-1))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(W.shape)
    return eye + A[..., None, None] * W + B[..., None, None] * (W @ W)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """se(3) twist -> SE(3) matrix.  xi [..., 6] = (rho: translation part, omega: rotation) -> [..., 4, 4].

    The true exponential: R = exp(omega^), t = V rho with V the left Jacobian of SO(3).
    """
    rho, w = xi[..., :3], xi[..., 3:]
    W = skew(w)
    A, B, C = _taylor_coeffs((w * w).sum(-1))
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    WW = W @ W
    R = eye + A[..., None, None] * W + B[..., None, None] * WW
    V = eye + B[..., None, None] * W + C[..., None, None] * WW
    t = (V @ rho[..., None])[..., 0]
    bottom = torch.tensor([0, 0, 0, 1], dtype=xi.dtype, device=xi.device).expand(*xi.shape[:-1], 1, 4)
    return torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> rotation vector (for evaluation; angles below pi).  R [..., 3, 3] -> [..., 3]."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    th = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    scale = torch.where(th < 1e-4, 0.5 + th**2 / 12, th / (2 * torch.sin(th)))
    return v * scale[..., None]


def compose_update(c2w0: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Apply an se(3) update in the camera frame: c2w = c2w0 @ exp(xi).  [...,4,4], [...,6] -> [...,4,4]."""
    return c2w0 @ se3_exp(xi)


def world_to_camera(x: torch.Tensor, c2w: torch.Tensor) -> torch.Tensor:
    """World points -> camera frame.  x [..., 3], c2w [..., 4, 4] (broadcast) -> [..., 3]."""
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    return ((x - t)[..., None, :] @ R)[..., 0, :]  # R^T (x - t), as row vectors


def project(x: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor):
    """pi(x, P, K) (eq. 1): world points -> pixels and z-depth.  x [...,3] -> uv [...,2], z [...]."""
    from kornia.geometry.camera import project_points

    xc = world_to_camera(x, c2w)
    return project_points(xc, K.to(xc.dtype)), xc[..., 2]


def backproject(uv: torch.Tensor, z: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """pi^-1(p, P, K, z) (eq. 2): pixels with z-depth -> world points.  uv [...,2], z [...] -> [...,3]."""
    from kornia.geometry.camera import unproject_points

    xc = unproject_points(uv, z[..., None], K.to(uv.dtype), normalize=False)  # [..., 3] with z = depth
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    return (R @ xc[..., None])[..., 0] + t


def pixel_grid(width: int, height: int, dtype=torch.float32) -> torch.Tensor:
    """All pixel centres (+0.5), row-major.  -> [H*W, 2] as (u, v)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], -1) + 0.5


def pixel_rays(uv: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor):
    """Rays through pixels.  uv [...,2], c2w [...,4,4], K [3,3] or [...,3,3] -> origins [...,3], directions [...,3].

    Directions are *not* unit: their camera-z component is 1, so the point at ray parameter
    t has z-depth t.
    """
    ones = torch.ones_like(uv[..., :1])
    d_cam = (torch.linalg.inv(K.to(uv.dtype)) @ torch.cat([uv, ones], -1)[..., None])[..., 0]  # [..., 3], z = 1
    R, t = c2w[..., :3, :3], c2w[..., :3, 3]
    d = (R @ d_cam[..., None])[..., 0]
    return t.expand_as(d), d


@dataclass
class Sim3:
    """A similarity x -> s R x + t (float64 numpy)."""

    s: float
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3]

    def apply_points(self, x: np.ndarray) -> np.ndarray:
        """x [..., 3] -> [..., 3]."""
        return self.s * x @ self.R.T + self.t

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        """Move cameras with the similarity (rotation and centre; scale affects only centres).  [N,4,4]."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.R @ out[:, :3, :3]
        out[:, :3, 3] = self.apply_points(out[:, :3, 3])
        return out


def _np64(a) -> np.ndarray:
    return a.detach().cpu().double().numpy() if torch.is_tensor(a) else np.asarray(a, np.float64)


def align_sim3(est_c2w, gt_c2w, with_rotation: bool = False) -> Sim3:
    """Sim(3) that best maps estimated camera centres onto ground truth (Umeyama, least squares).

    est_c2w, gt_c2w [N, 4, 4].  Centre both sets, SVD of the cross-covariance in float64,
    fix a reflection, then the optimal scale.  Rotation of the cameras is not used (BARF's protocol) unless
    ``with_rotation`` ("Sim(3) with rotation", CF-NeRF's protocol): each set also gets one point along every
    optical axis, C + l R e_z, so the camera orientations pull on the alignment.  CF-NeRF takes l = 1 unit; here
    l is each set's RMS centre spread, so the fit does not depend on the run's arbitrary scale (with both sets
    in the same units and a spread of 1 it is CF-NeRF's).
    """
    X, Y = _np64(est_c2w)[:, :3, 3], _np64(gt_c2w)[:, :3, 3]
    if with_rotation:
        lx = np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean())
        ly = np.sqrt(((Y - Y.mean(0)) ** 2).sum(1).mean())
        X = np.concatenate([X, X + lx * _np64(est_c2w)[:, :3, 2]])
        Y = np.concatenate([Y, Y + ly * _np64(gt_c2w)[:, :3, 2]])
    if len(X) < 2:
        raise ValueError("align_sim3 needs at least 2 cameras")
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    var_x = (Xc**2).sum() / len(X)
    if var_x < 1e-20:
        raise ValueError("align_sim3: the estimated camera centres coincide (no scale can be found)")
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_x)
    return Sim3(s, R, my - s * R @ mx)


def alignment_rotation_sd_deg(est_c2w, gt_c2w, sim: Sim3) -> float:
    """How firmly the camera centres fix the rotation of their Sim(3) alignment (:func:`align_sim3`, centres only):
    the standard deviation, in degrees, of the fitted rotation about its worst-constrained axis.

    est_c2w, gt_c2w [N,4,4] (the frames the alignment was fitted on), ``sim`` that fit.  With the residuals r_i of
    the aligned centres (isotropic noise sigma per coordinate, 3N - 7 degrees of freedom) and the ground-truth
    centres y_i about their mean, a small turn w moves the fit by [y_i]x w, so w has the covariance
    sigma^2 (sum |y_i|^2 I - y_i y_i^T)^-1: centres on a ring fix every axis; centres nearly on a line leave the
    turn about that line free, and rotation errors after such an alignment say more about the fit than the
    poses.  A lower bound when the residuals are systematic.  -> degrees (inf with fewer than 3 frames)."""
    X, Y = _np64(est_c2w)[:, :3, 3], _np64(gt_c2w)[:, :3, 3]
    dof = 3 * len(X) - 7
    if dof <= 0:
        return float("inf")
    r = sim.apply_points(X) - Y  # [N,3]
    sigma2 = float((r ** 2).sum() / dof)
    Yc = Y - Y.mean(0)
    inertia = (Yc ** 2).sum() * np.eye(3) - Yc.T @ Yc  # [3,3]
    lam = float(np.linalg.eigvalsh(inertia)[0])
    return float(np.degrees(np.sqrt(sigma2 / lam))) if lam > 0 else float("inf")


def relative_rotation_errors_deg(est_c2w, gt_c2w) -> np.ndarray:
    """Alignment-free rotation errors: for every pair i < j, the angle between the estimated relative rotation
    R_i^T R_j and the true one.  No Sim(3) is fitted, so a loose alignment (:func:`alignment_rotation_sd_deg`)
    cannot enter.  est_c2w, gt_c2w [N,4,4] -> [N(N-1)/2] degrees (empty below 2 frames)."""
    E, G = _np64(est_c2w)[:, :3, :3], _np64(gt_c2w)[:, :3, :3]
    i, j = np.triu_indices(len(E), 1)
    return rotation_error_deg(np.swapaxes(E[i], -1, -2) @ E[j], np.swapaxes(G[i], -1, -2) @ G[j])


def exact_rotations(c2w: np.ndarray) -> np.ndarray:
    """c2w [N,4,4] float64 with each rotation replaced by its nearest rotation (SVD): float32 composition leaves
    ~1e-7 of non-orthogonality, which written files would carry (exports then round-trip only to 1e-7)."""
    c2w = np.array(c2w, np.float64, copy=True)
    U, _, Vt = np.linalg.svd(c2w[:, :3, :3])
    c2w[:, :3, :3] = U @ Vt
    return c2w


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees.  [..., 3, 3] x2 -> [...].

    atan2(sin, cos) of the relative rotation R1 R2^T rather than arccos of its trace alone, which loses half the
    digits near 0 (arccos(1 - e) ~ sqrt(2 e): 1e-16 of rounding reads as 1e-6 degrees)."""
    R1, R2 = np.asarray(R1, np.float64), np.asarray(R2, np.float64)
    D = R1 @ np.swapaxes(R2, -1, -2)
    cos = (np.trace(D, axis1=-2, axis2=-1) - 1) / 2
    w = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    sin = np.linalg.norm(w, axis=-1) / 2
    return np.degrees(np.arctan2(sin, cos))


def pose_errors(est_c2w, gt_c2w, align: bool | Sim3 = True) -> dict:
    """Pose errors after Sim(3) alignment of camera centres.

    Returns per-frame ``rot_deg``, ``trans`` (camera-centre distance, in GT units) and ``trans_w2c`` (BARF's:
    distance of the world-to-camera translations), their means, ``trans_rel`` (mean centre error / GT
    trajectory's bounding-box diagonal), the ``extent`` used, and the alignment ``sim3``.
    """
    est, gt = _np64(est_c2w), _np64(gt_c2w)
    sim = align if isinstance(align, Sim3) else (align_sim3(est, gt) if align else Sim3(1.0, np.eye(3), np.zeros(3)))
    al = sim.apply_c2w(est)
    rot = rotation_error_deg(al[:, :3, :3], gt[:, :3, :3])
    tr = np.linalg.norm(al[:, :3, 3] - gt[:, :3, 3], axis=-1)
    # BARF's translation error: on the world-to-camera t = -R^T C of the aligned and the true camera
    t_w2c = lambda P: -np.einsum("nji,nj->ni", P[:, :3, :3], P[:, :3, 3])  # noqa: E731  [N,3]
    tr_w2c = np.linalg.norm(t_w2c(al) - t_w2c(gt), axis=-1)
    C = gt[:, :3, 3]
    extent = float(np.linalg.norm(C.max(0) - C.min(0)))
    return {"rot_deg": rot, "trans": tr, "trans_w2c": tr_w2c, "rot_mean": float(rot.mean()),
            "trans_mean": float(tr.mean()), "trans_w2c_mean": float(tr_w2c.mean()),
            "trans_rel": float(tr.mean() / max(extent, 1e-12)), "extent": extent, "sim3": sim, "aligned": al}


# =============================================================================================
# 2  Rendering
# =============================================================================================


def c2f_weights(alpha: float, L: int, device=None) -> torch.Tensor:
    """BARF's coarse-to-fine band weights w_k(alpha) = (1 - cos(pi clamp(alpha - k, 0, 1))) / 2.  -> [L].

    ``alpha`` counts unlocked bands (0 .. L); alpha >= L gives all ones.
    """
    k = torch.arange(L, dtype=torch.float32, device=device)
    return (1 - torch.cos(math.pi * (alpha - k).clamp(0, 1))) / 2


def positional_encoding(x: torch.Tensor, L: int, alpha: float | None = None) -> torch.Tensor:
    """[x, sin(2^k pi x), cos(2^k pi x)]_k, bands weighted by c2f_weights.  [..., D] -> [..., D (1 + 2L)]."""
    if L == 0:
        return x
    freq = (2.0 ** torch.arange(L, dtype=x.dtype, device=x.device)) * math.pi  # [L]
    xb = x[..., None, :] * freq[:, None]  # [..., L, D]
    enc = torch.cat([torch.sin(xb), torch.cos(xb)], -1)  # [..., L, 2D]
    if alpha is not None:
        enc = enc * c2f_weights(alpha, L, x.device).to(x.dtype)[:, None]
    return torch.cat([x, enc.flatten(-2)], -1)


class MLPField(nn.Module):
    """The paper's (BARF's) field: 8 x 128 ReLU MLP, skip at the 5th layer, PE L=10 / L=4.

    forward(x [...,3] normalised to ~[-1,1], d [...,3] unit, alpha) -> rgb [...,3], sigma [...].
    ``alpha`` (0..pe_pos) is the coarse-to-fine progress in bands; None = all bands.
    """

    def __init__(self, depth: int = 8, width: int = 128, skip: int = 4, pe_pos: int = 10, pe_dir: int = 4):
        super().__init__()
        self.pe_pos, self.pe_dir, self.skip = pe_pos, pe_dir, skip
        d_in = 3 * (1 + 2 * pe_pos)
        self.layers = nn.ModuleList()
        for i in range(depth):
            n_in = d_in if i == 0 else width + (d_in if i == skip else 0)
            self.layers.append(nn.Linear(n_in, width))
        self.sigma = nn.Linear(width, 1)
        self.feat = nn.Linear(width, width)
        self.rgb = nn.Sequential(nn.Linear(width + (3 * (1 + 2 * pe_dir) if pe_dir else 0), width // 2), nn.ReLU(),
                                 nn.Linear(width // 2, 3))
        self.levels = pe_pos  # what alpha counts

    def forward(self, x, d, alpha=None):
        ex = positional_encoding(x, self.pe_pos, alpha)
        h = ex
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, ex], -1)
            h = F.relu(layer(h))
        sigma = F.softplus(self.sigma(h)[..., 0])
        f = self.feat(h)
        if self.pe_dir:
            f = torch.cat([f, positional_encoding(d, self.pe_dir, alpha)], -1)
        return torch.sigmoid(self.rgb(f)), sigma


class TriPlaneField(nn.Module):
    """Fast CPU field: multi-resolution tri-plane features + a small decoder MLP.

    Each level holds three feature planes (xy, xz, yz) of ``res x res x channels``; a point's
    features are bilinear samples from every plane and level, concatenated.  Coarse-to-fine
    acts on levels: level 0 is always on and level k >= 1 is weighted by w_{k-1}(alpha),
    so alpha runs from 0 to len(res) - 1.

    forward(x [...,3] normalised to ~[-1,1], d [...,3] unit, alpha) -> rgb [...,3], sigma [...].
    """

    def __init__(self, res=(16, 32, 64, 128), channels: int = 4, width: int = 64, pe_dir: int = 0,
                 init_scale: float = 0.1, density_bias: float = -1.0):
        super().__init__()
        self.res, self.pe_dir, self.density_bias, self.init_scale = tuple(res), pe_dir, density_bias, init_scale
        self.planes = nn.ParameterList([nn.Parameter(init_scale * (2 * torch.rand(3, channels, r, r) - 1))
                                        for r in self.res])
        n_in = 3 * channels * len(self.res)
        self.decoder = nn.Sequential(nn.Linear(n_in, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.sigma = nn.Linear(width, 1)
        self.rgb = nn.Linear(width + (3 * (1 + 2 * pe_dir) if pe_dir else 0), 3)
        self.levels = len(self.res) - 1

    def features(self, x: torch.Tensor, alpha=None) -> torch.Tensor:
        """Plane features.  x [M, 3] -> [M, 3 * channels * levels]."""
        coords = torch.stack([x[:, [0, 1]], x[:, [0, 2]], x[:, [1, 2]]])[:, None]  # [3, 1, M, 2]
        w = None if alpha is None else c2f_weights(alpha, len(self.res) - 1, x.device)
        out = []
        for k, plane in enumerate(self.planes):
            f = F.grid_sample(plane, coords, mode="bilinear", padding_mode="border", align_corners=False)
            f = f[:, :, 0].permute(2, 0, 1).reshape(len(x), -1)  # [M, 3 * C]
            if w is not None and k > 0:
                f = f * w[k - 1]
            out.append(f)
        return torch.cat(out, -1)

    def forward(self, x, d, alpha=None):
        shape = x.shape[:-1]
        h = self.decoder(self.features(x.reshape(-1, 3), alpha))
        sigma = F.softplus(self.sigma(h)[:, 0] + self.density_bias)
        inside = (x.reshape(-1, 3).abs() <= 1).all(-1)  # no density outside the planes' box
        sigma = torch.where(inside, sigma, torch.zeros_like(sigma))
        if self.pe_dir:
            h = torch.cat([h, positional_encoding(d.reshape(-1, 3), self.pe_dir)], -1)
        rgb = torch.sigmoid(self.rgb(h))
        return rgb.reshape(*shape, 3), sigma.reshape(shape)

    @torch.no_grad()
    def rebox(self, scale: torch.Tensor, shift: torch.Tensor, generator=None):
        """Move the field into a new box without losing what it learnt: a point at new normalised coordinates y
        was at y * scale + shift in the old ones (scale, shift [3], per axis).  Each plane is resampled there
        (bilinear); texels that fall outside the old box get fresh initial features (the old field had no
        density there, so nothing is lost)."""
        axes = ((0, 1), (0, 2), (1, 2))  # the planes' (width, height) axes, as in features()
        for plane in self.planes:
            r = plane.shape[-1]
            t = (torch.arange(r, dtype=plane.dtype) + 0.5) / r * 2 - 1  # texel centres [r] (align_corners=False)
            grids, outside = [], []
            for a, b in axes:
                u, v = t * scale[a] + shift[a], t * scale[b] + shift[b]  # old coordinates along each axis [r]
                vv, uu = torch.meshgrid(v, u, indexing="ij")  # [r, r]: rows along the height axis
                grids.append(torch.stack([uu, vv], -1))
                outside.append((uu.abs() > 1) | (vv.abs() > 1))
            new = F.grid_sample(plane.data, torch.stack(grids), mode="bilinear", padding_mode="border",
                                align_corners=False)  # [3, C, r, r]
            fresh = self.init_scale * (2 * torch.rand(plane.shape, generator=generator) - 1).to(plane)
            plane.data.copy_(torch.where(torch.stack(outside)[:, None], fresh, new))

    def tv_loss(self) -> torch.Tensor:
        """Total variation of the planes (mean squared difference of neighbours), summed over levels."""
        tv = 0.0
        for p in self.planes:
            tv = tv + (p[..., 1:, :] - p[..., :-1, :]).pow(2).mean() + (p[..., :, 1:] - p[..., :, :-1]).pow(2).mean()
        return tv


def make_field(cfg) -> nn.Module:
    """The field a config asks for ('triplane' or 'mlp')."""
    if cfg.field == "mlp":
        return MLPField(cfg.mlp_depth, cfg.mlp_width, cfg.mlp_skip, cfg.pe_pos, cfg.pe_dir)
    if cfg.field == "triplane":
        return TriPlaneField(cfg.plane_res, cfg.plane_channels, cfg.decoder_width, pe_dir=0)
    raise ValueError(f"unknown field '{cfg.field}' (use triplane or mlp)")


def sample_depths(n_rays: int, n_samples: int, near, far, stratified: bool = True, generator=None,
                  device=None, spacing: str = "inverse") -> torch.Tensor:
    """z-depths along each ray between near and far, one per equal step (jittered within it when stratified).

    spacing 'inverse': equal steps in inverse depth (fine near the camera, coarse far away: the step at z is
    z^2 (1/near - 1/far) / S); 'log': equal steps in log depth (the same relative step z ln(far/near) / S at
    every depth).  near, far: floats or tensors [R].  -> t [R, S], increasing.
    """
    s = (torch.arange(n_samples, device=device, dtype=torch.float32) + 0.5)[None].expand(n_rays, n_samples)
    if stratified:
        s = s + (torch.rand(n_rays, n_samples, generator=generator, device=device) - 0.5)
    s = s / n_samples
    near = torch.as_tensor(near, dtype=torch.float32, device=device).reshape(-1, 1)
    far = torch.as_tensor(far, dtype=torch.float32, device=device).reshape(-1, 1)
    if spacing == "log":
        return near * (far / near) ** s
    if spacing != "inverse":
        raise ValueError(f"sample_depths: spacing must be 'inverse' or 'log', got {spacing!r}")
    return 1.0 / (1.0 / near * (1 - s) + 1.0 / far * s)


def composite(sigma: torch.Tensor, rgb: torch.Tensor, t: torch.Tensor, dnorm: torch.Tensor, white_bg=False) -> dict:
    """Volume rendering (eq. 4-5) along rays with samples at z-depths t.

    sigma [R,S], rgb [R,S,3], t [R,S] (z-depth), dnorm [R] (metric length per unit z) ->
    rgb [R,3], depth [R] (expected z-depth of the visible surface: sum w t / opacity),
    opacity [R], weights [R,S].  The last interval is open (1e10).
    """
    delta = torch.cat([t[:, 1:] - t[:, :-1], torch.full_like(t[:, :1], 1e10)], -1) * dnorm[:, None]
    alpha = 1 - torch.exp(-sigma * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1] + 1e-10], -1), -1)
    w = alpha * trans  # [R, S]
    acc = w.sum(-1)
    out_rgb = (w[..., None] * rgb).sum(-2)
    if white_bg:
        out_rgb = out_rgb + (1 - acc[:, None])
    depth = (w * t).sum(-1) / acc.clamp_min(1e-6)
    return {"rgb": out_rgb, "depth": depth, "opacity": acc, "weights": w}


def border_pixels(images, border: int = 2) -> np.ndarray:
    """The outer ``border`` pixels of every image (fewer where an image is under 4x that size), images [N,H,W,3]
    -> [P,3]."""
    a = np.asarray(images)
    b = int(max(1, min(border, a.shape[1] // 4, a.shape[2] // 4)))
    return np.concatenate([a[:, :b].reshape(-1, 3), a[:, -b:].reshape(-1, 3),
                           a[:, b:-b, :b].reshape(-1, 3), a[:, b:-b, -b:].reshape(-1, 3)])


def estimate_background(images, border: int = 2, near: float = 0.1, share: float = 0.6) -> tuple[str, float]:
    """Beyond the paper: is the sequence an object on white?  images [N,H,W,3] in [0,1].  Looks at the outer
    ``border`` pixels of every image: 'white' when more than ``share`` of them are within ``near`` of white in
    every channel (composite the residual transmittance on white, as NeRF does for its Blender scenes), else
    'black' (nothing added: a dark background, or none).  -> (name, the share of border pixels near white)."""
    ring = border_pixels(images, border)  # [P,3]
    white = float((ring.min(-1) >= 1.0 - near).mean()) if len(ring) else 0.0
    return ("white" if white > share else "black"), white


def resolve_background(cfg, images):
    """cfg with ``background`` decided ('auto' -> :func:`estimate_background` of ``images``) and ``white_bg`` set
    from it; a config already decided comes back as it is, so a resumed run decides the same."""
    name = estimate_background(images)[0] if cfg.background == "auto" else cfg.background
    if name == cfg.background and cfg.white_bg == (name == "white"):
        return cfg
    return cfg.replace(background=name, white_bg=name == "white")


def contract(y: torch.Tensor, inner: float = 0.75) -> torch.Tensor:
    """mip-NeRF 360's scene contraction in its L-infinity form (as grid fields use it), on box-normalised points
    y [..., 3]: the box |y| <= 1 maps to the inner ``inner`` of the cube, a point at n > 1 box radii to
    inner + (1 - inner)(1 - 1/n) along its own direction, so all of space lands inside [-1, 1]^3.  [..., 3]"""
    n = y.abs().amax(-1, keepdim=True).clamp_min(1e-9)  # L-infinity norm [..., 1]
    outer = (inner + (1 - inner) * (1 - 1 / n)) * y / n
    return torch.where(n <= 1, inner * y, outer)


@dataclass
class SceneBox:
    """Maps world points into the field's normalised coordinates [-1, 1]^3.

    Without contraction: y = (x - center) / radius, and the field has no density where |y| > 1.  With
    ``contract`` (:func:`contract`): the box fills the inner ``inner`` of the cube and all of the space outside it
    is squeezed into the shell beyond, so a wall or a sky behind the box still gets a depth.
    """

    center: torch.Tensor  # [3]
    radius: float
    contract: bool = False
    inner: float = 0.75
    spacing: str = "inverse"  # how rays through this box sample depth: see sample_depths

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.center.to(x)) / self.radius  # [..., 3]
        return contract(y, self.inner) if self.contract else y


def bounds_from_depth(depths, c2w, K, margin: float = 1.05, step: int = 4):
    """Scene box, near and far for a scene with known poses and depth (synthetic data, an RGB-D capture).

    depths [N,H,W] z-depth (non-finite or <= 0: no surface), c2w [N,4,4], K [3,3] or [N,3,3].  The box is the
    cube around the back-projected surface points (every ``step``-th pixel) and the camera centres, grown by
    ``margin``; near and far bracket the depths (0.9 x the smallest, ``margin`` x the largest).
    -> (SceneBox, near, far).  Runs from images alone get theirs from the config or :func:`object_bounds`.
    """
    depths, c2w = np.asarray(depths, np.float64), np.asarray(c2w, np.float64)
    Ks = np.broadcast_to(np.asarray(K, np.float64), (len(c2w), 3, 3))
    pts, zs = [c2w[:, :3, 3]], []
    for D, P, Kk in zip(depths, c2w, Ks):
        v, u = np.mgrid[0:D.shape[0]:step, 0:D.shape[1]:step]
        z = D[v, u]
        ok = np.isfinite(z) & (z > 0)
        xn = np.stack([(u[ok] + 0.5 - Kk[0, 2]) / Kk[0, 0], (v[ok] + 0.5 - Kk[1, 2]) / Kk[1, 1], np.ones(ok.sum())], 1)
        pts.append((xn * z[ok, None]) @ P[:3, :3].T + P[:3, 3])  # [M, 3] world points
        zs.append(z[ok])
    pts, zs = np.concatenate(pts), np.concatenate(zs)
    if not len(zs):
        raise ValueError("bounds_from_depth: no finite positive depth in any frame")
    lo, hi = pts.min(0), pts.max(0)
    box = SceneBox(torch.tensor((lo + hi) / 2, dtype=torch.float32), float(margin * (hi - lo).max() / 2))
    return box, float(0.9 * zs.min()), float(margin * zs.max())


def render_rays(field: nn.Module, o: torch.Tensor, d: torch.Tensor, box: SceneBox, near, far, n_samples: int,
                alpha=None, stratified: bool = True, white_bg: bool = False, generator=None) -> dict:
    """Render rays o [R,3], d [R,3] (camera-z of d = 1) -> rgb [R,3], depth [R], opacity [R], weights, t."""
    t = sample_depths(len(o), n_samples, near, far, stratified, generator, o.device, box.spacing).to(o.dtype)  # [R, S]
    x = o[:, None] + t[..., None] * d[:, None]  # [R, S, 3]
    dnorm = d.norm(dim=-1)
    dirs = (d / dnorm[:, None])[:, None].expand_as(x)
    rgb, sigma = field(box.normalise(x), dirs, alpha)
    out = composite(sigma, rgb, t, dnorm, white_bg)
    out["t"] = t
    return out


def render_image(field, c2w: torch.Tensor, K: torch.Tensor, width: int, height: int, box: SceneBox, near, far,
                 n_samples: int, alpha=None, white_bg=False, chunk: int = 4096) -> dict:
    """Render a full image without gradients (deterministic mid-interval samples).

    -> rgb [H,W,3], depth [H,W], opacity [H,W].
    """
    uv = pixel_grid(width, height)
    outs = {"rgb": [], "depth": [], "opacity": []}
    with torch.no_grad():
        for i in range(0, len(uv), chunk):
            o, d = pixel_rays(uv[i:i + chunk], c2w.float(), K.float())
            r = render_rays(field, o, d, box, near, far, n_samples, alpha, stratified=False, white_bg=white_bg)
            for k in outs:
                outs[k].append(r[k])
    return {"rgb": torch.cat(outs["rgb"]).reshape(height, width, 3),
            "depth": torch.cat(outs["depth"]).reshape(height, width),
            "opacity": torch.cat(outs["opacity"]).reshape(height, width)}


def distortion_loss(weights: torch.Tensor, t: torch.Tensor, near, far) -> torch.Tensor:
    """mip-NeRF 360's distortion loss in normalised inverse depth s in [0, 1]: it pulls each
    ray's weights into one compact surface, which removes semi-transparent fog and with it
    the bias of the expected depth.  weights, t [R, S] -> scalar.

    L = sum_ij w_i w_j |s_i - s_j| + 1/3 sum_i w_i^2 ds_i, computed in O(S) with cumulative sums.
    """
    near = torch.as_tensor(near, dtype=t.dtype).reshape(-1, 1)
    far = torch.as_tensor(far, dtype=t.dtype).reshape(-1, 1)
    s = (1 / t - 1 / near) / (1 / far - 1 / near)  # [R, S], increasing
    ds = torch.cat([s[:, 1:] - s[:, :-1], (1 - s[:, -1:]).clamp_min(0)], -1)
    w_before = torch.cumsum(weights, -1) - weights
    ws_before = torch.cumsum(weights * s, -1) - weights * s
    pair = 2 * (weights * (s * w_before - ws_before)).sum(-1)
    return (pair + (weights**2 * ds).sum(-1) / 3).mean()


def photometric_loss(rgb_pred: torch.Tensor, rgb_gt: torch.Tensor) -> torch.Tensor:
    """Mean squared colour error (eq. 6).  [R,3] x2 -> scalar."""
    return ((rgb_pred - rgb_gt) ** 2).mean()


def random_pixels(n_frames: int, width: int, height: int, n: int, generator=None, frames=None):
    """Draw n random pixels (+0.5 centres) from the given frames.  -> frame index [n], uv [n, 2], (row, col)."""
    pool = torch.as_tensor(frames if frames is not None else range(n_frames))
    fi = pool[torch.randint(0, len(pool), (n,), generator=generator)]
    r = torch.randint(0, height, (n,), generator=generator)
    c = torch.randint(0, width, (n,), generator=generator)
    return fi, torch.stack([c, r], -1).float() + 0.5, (r, c)


def regularisers(field, out: dict, near, far, cfg) -> torch.Tensor:
    """Distortion loss on the rendered rays + TV on tri-plane features, weighted by the config."""
    reg = torch.zeros(())
    if cfg.dist_weight > 0:
        reg = reg + cfg.dist_weight * distortion_loss(out["weights"], out["t"], near, far)
    if hasattr(field, "tv_loss") and cfg.tv_weight > 0:
        reg = reg + cfg.tv_weight * field.tv_loss()
    return reg


def fit_field(images: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor, cfg, box: SceneBox, near, far,
              iters: int, field=None, lr: float | None = None, seed: int = 0, callback=None, every: int = 50):
    """Fit a field to images with *fixed, known* poses (photometric loss + TV).  Notebook 02's lesson.

    images [N,H,W,3], c2w [N,4,4].  -> (field, history list of (iteration, loss)).
    """
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    field = field if field is not None else make_field(cfg)
    opt = torch.optim.Adam(field.parameters(), lr or cfg.lr_field)
    N, H, W = images.shape[:3]
    hist = []
    for it in range(iters):
        fi, uv, (r, c) = random_pixels(N, W, H, cfg.batch_rays, g)
        o, d = pixel_rays(uv, c2w[fi].float(), K.float())
        out = render_rays(field, o, d, box, near, far, cfg.n_samples, None, True, cfg.white_bg, g)
        loss = photometric_loss(out["rgb"], images[fi, r, c])
        loss = loss + regularisers(field, out, near, far, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % every == 0 or it == iters - 1:
            hist.append((it, float(loss.detach())))
            if callback:
                callback(it, float(loss.detach()), field)
    return field, hist


# =============================================================================================
# 3  Reprojection loss
# =============================================================================================


def select_sparse(q, p, conf, n_m: int = 10000, t_m: float = 0.2, seed: int = 0):
    """M_sparse (paper §3.2): keep at most N_m matches with confidence > t_m, drawn at random.

    q, p [M,2], conf [M] (numpy) -> the kept q, p, conf.
    """
    q, p, conf = np.asarray(q), np.asarray(p), np.asarray(conf)
    keep = np.flatnonzero(conf > t_m)
    if len(keep) > n_m:
        keep = np.sort(np.random.default_rng(seed).choice(keep, n_m, replace=False))
    return q[keep], p[keep], conf[keep]


def uniform_background(images, near: float = 0.1, share: float = 0.6) -> str:
    """'black' or 'white' where more than ``share`` of the images' border pixels (:func:`border_pixels`) are within
    ``near`` of it in every channel (the more common of the two), else 'none'.  images [N,H,W,3] in [0, 1]."""
    ring = border_pixels(images)  # [P,3]
    black, white = float((ring.max(-1) <= near).mean()), float((ring.min(-1) >= 1.0 - near).mean())
    if max(black, white) <= share:
        return "none"
    return "white" if white > black else "black"


def contour_band(images, px: float, near: float = 0.1, share: float = 0.6) -> tuple[np.ndarray | None, str]:
    """Beyond the paper: where an object's occluding contour meets a uniform background.  images [N,H,W,3] in
    [0, 1].  When more than ``share`` of the images' outer 2 pixels are within ``near`` of black (every channel) or
    of white, each image's background is the region of pixels that near that colour which touches the border
    (4-connected, so a dark patch inside the object is not background), and the band is every pixel within ``px``
    of it (the background included).  A keypoint in the band sees the contour, a silhouette that slides over the
    surface as the view turns rather than a fixed 3D point; matched over small steps, such keypoints stay within a
    pixel of the epipolar geometry and bias it.  -> (band [N,H,W] bool or None, 'black' / 'white' / 'none')."""
    import cv2

    a = np.asarray(images, np.float32)
    colour = uniform_background(a, near, share) if px > 0 else "none"
    if colour == "none":
        return None, "none"
    near_bg = a.min(-1) >= 1.0 - near if colour == "white" else a.max(-1) <= near  # [N,H,W]
    band = np.zeros(near_bg.shape, bool)
    for k, m in enumerate(near_bg.astype(np.uint8)):
        _, lab = cv2.connectedComponents(m, connectivity=4)
        rim = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
        bg = np.isin(lab, rim[rim > 0])  # [H,W]
        band[k] = cv2.distanceTransform((~bg).astype(np.uint8), cv2.DIST_L2, 5) < px  # distance to the background
    return band, colour


def off_band(band_a: np.ndarray, band_b: np.ndarray, q, p) -> np.ndarray:
    """Which matches q [M,2] (in image a) <-> p [M,2] (in b), pixels with +0.5 centres, lie outside both images'
    contour bands (:func:`contour_band`, [H,W] each).  -> [M] bool."""
    q, p = np.asarray(q, np.float64).reshape(-1, 2), np.asarray(p, np.float64).reshape(-1, 2)
    H, W = band_a.shape

    def inside(band, x):
        u = np.clip(np.floor(x[:, 0]).astype(int), 0, W - 1)
        v = np.clip(np.floor(x[:, 1]).astype(int), 0, H - 1)
        return band[v, u]

    return ~(inside(band_a, q) | inside(band_b, p))


def draw_correspondences(pairs: list, n_total: int = 256, generator=None, every_edge: bool = False) -> list:
    """Draw N_s = n_total / len(E) matches from each pair (with replacement when a pair has fewer).

    Where more pairs have matches than ``n_total`` (N_s below one), one match from each of ``n_total`` pairs picked
    at random (``every_edge``: one from every pair instead).
    pairs: [(q [M,2], p [M,2], conf [M]) torch tensors] -> the same list of subsets (empty for pairs not picked).
    """
    if not pairs:
        return []
    n_s = max(1, n_total // len(pairs))
    nz = [k for k, m in enumerate(pairs) if len(m[0])]
    if n_s == 1 and len(nz) > n_total and not every_edge:
        picked, idx = _pick_edges(torch.as_tensor([len(pairs[k][0]) for k in nz]), n_total, generator)
        got = dict(zip((nz[k] for k in picked.tolist()), idx.tolist()))
        return [tuple(x[[got[k]]] if k in got else x[:0] for x in m) for k, m in enumerate(pairs)]
    out = []
    for q, p, c in pairs:
        if len(q) == 0:
            out.append((q, p, c))
            continue
        idx = torch.randint(0, len(q), (n_s,), generator=generator)
        out.append((q[idx], p[idx], c[idx]))
    return out


def _pick_edges(sizes: torch.Tensor, n: int, generator=None):
    """``n`` of the edges (without replacement, in edge order) and one match index of each, uniform.
    sizes [E] (each > 0, E > n) -> (edges [n], match index [n] within each edge)."""
    picked = torch.randperm(len(sizes), generator=generator)[:n].sort().values
    m = sizes[picked]
    u = torch.rand(n, generator=generator, dtype=torch.float64)
    return picked, torch.minimum((u * m).long(), m - 1)


def reproject(q: torch.Tensor, z: torch.Tensor, c2w1: torch.Tensor, c2w2: torch.Tensor, K: torch.Tensor,
              K2: torch.Tensor | None = None):
    """p' = pi(pi^-1(q, P1, K1, z), P2, K2): move pixels q of image 1 into image 2.  q [M,2], z [M] -> [M,2].

    K is image 1's intrinsics ([3,3] or [M,3,3]); K2 image 2's (default: the same).
    """
    x = backproject(q, z, c2w1, K)
    uv, _ = project(x, c2w2, K if K2 is None else K2)
    return uv


def reprojection_error(p_hat: torch.Tensor, p: torch.Tensor, conf: torch.Tensor, cap: float = 0.0) -> torch.Tensor:
    """Eq. 9: mean(a * |p' - p|_1); with ``cap`` > 0 each match's error is capped at cap pixels."""
    e = (p_hat - p).abs().sum(-1)
    if cap > 0:
        e = cap * torch.tanh(e / cap)  # smooth cap: ~L1 below cap, bounded above
    return (conf * e).mean()


def reprojection_loss(field, q, p, conf, c2w1, c2w2, K, box: SceneBox, near, far, n_samples: int,
                      alpha=None, cap: float = 0.0, generator=None, stratified: bool = True, K2=None):
    """L_rp for one pair: render z(q) with the current field from P1, back-project, project with P2.

    Gradients reach both poses and, through the rendered depth, the field.  -> (loss, p' [M,2], z [M]).
    """
    o, d = pixel_rays(q, c2w1, K)
    z = render_rays(field, o, d, box, near, far, n_samples, alpha, stratified=stratified,
                    generator=generator)["depth"]
    p_hat = reproject(q, z, c2w1, c2w2, K, K2)
    return reprojection_error(p_hat, p, conf, cap), p_hat, z


def sampson_px(q: torch.Tensor, p: torch.Tensor, c2w1: torch.Tensor, c2w2: torch.Tensor, K: torch.Tensor,
               K2: torch.Tensor | None = None):
    """Sampson distance (pixels) of matches q <-> p to the epipolar geometry of poses P1, P2 (kornia's F).

    q, p [M,2], c2w [M,4,4] or [4,4], K (image 1) and K2 (image 2, default K) [3,3] or [M,3,3] -> [M].
    Blind to the global scale; 0 where P1 and P2 share a centre.
    """
    from kornia.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_epipolar_distance

    if c2w1.dim() == c2w2.dim() == K.dim() == 2 and (K2 is None or K2.dim() == 2):
        M, q, p = 1, q[None], p[None]  # one pair of cameras: one F for every match ([1, M, 2] points)
    else:
        M, q, p = len(q), q[:, None], p[:, None]  # a pair of cameras per match ([M, 1, 2] points)
    c2w1, c2w2 = c2w1.expand(M, 4, 4), c2w2.expand(M, 4, 4)
    # no baseline (e.g. a new pose started at P_{i-1}): no epipolar geometry, so those matches count 0 and
    # get no gradient; a stand-in pose keeps the arithmetic finite
    valid = (c2w2[:, :3, 3] - c2w1[:, :3, 3]).norm(dim=-1) > 1e-6  # [M]
    shift = torch.zeros_like(c2w2)
    shift[:, 0, 3] = 1.0
    c2w2 = torch.where(valid[:, None, None], c2w2, c2w1.detach() + shift)
    w1, w2 = torch.linalg.inv(c2w1), torch.linalg.inv(c2w2)  # world-to-camera
    E = essential_from_Rt(w1[:, :3, :3], w1[:, :3, 3:], w2[:, :3, :3], w2[:, :3, 3:])  # [M,3,3]
    K1b, K2b = K.expand(M, 3, 3), (K if K2 is None else K2).expand(M, 3, 3)
    d2 = sampson_epipolar_distance(q, p, fundamental_from_essential(E, K1b, K2b), squared=True).reshape(-1)  # [M]
    return torch.where(valid, torch.sqrt(d2 + 1e-8), torch.zeros_like(d2))


def epipolar_error(q: torch.Tensor, p: torch.Tensor, conf: torch.Tensor, c2w1: torch.Tensor, c2w2: torch.Tensor,
                   K: torch.Tensor, cap: float = 0.0, K2: torch.Tensor | None = None) -> torch.Tensor:
    """Beyond the paper: mean(a * d_S(q, p)), d_S the Sampson distance of the matches to P1, P2 (pixels).

    Needs no depth, so the field's depth errors do not bias it: it pins relative rotation and the direction of
    translation, while L_rp (through z) fixes scale.  q, p [M,2], conf [M], c2w [M,4,4].
    """
    e = sampson_px(q, p, c2w1, c2w2, K, K2)
    if cap > 0:
        e = cap * torch.tanh(e / cap)
    return (conf * e).mean()


def relative_rotation_error(Ra: torch.Tensor, Rb: torch.Tensor, Rab: torch.Tensor, delta_deg: float = 1.0):
    """Beyond the paper: Huber of the angle (degrees) between the poses' relative rotation R_a^T R_b and the one
    the edge's matches measured (its essential matrix), per edge -- the term of rotation averaging.

    Ra, Rb, Rab [E,3,3] (c2w rotations; Rab = camera b's axes in camera a's frame) -> [E].  Unlike the epipolar
    term it cannot be traded for a change of translation, and it costs one 3x3 product per edge, so every edge
    counts in every iteration.
    """
    D = Ra.transpose(-1, -2) @ Rb - Rab
    chord = torch.sqrt((D**2).sum((-1, -2)) + 1e-12)  # = 2 sqrt(2) sin(theta / 2)
    theta = torch.rad2deg(2 * torch.asin((chord / (2 * 2**0.5)).clamp(max=1.0)))
    return huber(theta, delta_deg)


# ---------------------------------------------------------------------------------------------
# 3b  Beyond the paper: multi-view tracks and sparse bundle adjustment (the lesson of SfM)
# ---------------------------------------------------------------------------------------------


@dataclass
class Tracks:
    """Feature tracks chained from pairwise matches: observation o is pixel ``uv[o]`` of frame ``frame[o]`` and
    belongs to track ``track[o]`` (0 .. n-1).  Each track sees a frame at most once."""

    frame: torch.Tensor  # [O] long
    uv: torch.Tensor  # [O, 2] pixels (+0.5 centres)
    track: torch.Tensor  # [O] long
    n: int  # number of tracks


def _unique_rows(a: np.ndarray):
    """``np.unique(a, axis=0, return_inverse=True)`` for rows (frame, 64 u, 64 v) of int64 ``a`` [M, 3], packed
    into one int64 key each (21 bits a field, order kept), which sorts ~20x faster than rows do; rows outside
    that range take numpy's row-wise path.  -> (unique rows [U, 3], inverse [M])"""
    off, lim = 1 << 20, 1 << 21
    if len(a) and a[:, 0].min() >= 0 and a[:, 0].max() < lim and np.abs(a[:, 1:]).max() < off:
        key = (a[:, 0] << 42) | ((a[:, 1] + off) << 21) | (a[:, 2] + off)
        uk, inv = np.unique(key, return_inverse=True)
        rows = np.stack([uk >> 42, ((uk >> 21) & (lim - 1)) - off, (uk & (lim - 1)) - off], 1)
        return rows, inv.ravel()
    rows, inv = np.unique(a, axis=0, return_inverse=True)
    return rows, inv.ravel()


def build_tracks(pairs: dict, edges: list, min_len: int = 2) -> Tracks:
    """Chain the verified matches of ``edges`` into tracks (connected components of the match graph).

    An observation is a (frame, pixel) pair: a keypoint matched in several pairs has the same coordinates in
    each (features are computed once per image), so it joins them.  A component that holds two different
    pixels of one frame is a conflict (matches that disagree) and is dropped whole.  pairs {(i, j): (q, p, c)}
    with i < j, edges [(i, j)].  -> Tracks with at least ``min_len`` observations each.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rows, links = [], []
    for a, b in edges:
        key = (min(a, b), max(a, b))
        if key not in pairs or len(pairs[key][0]) == 0:
            continue
        q, p, _ = pairs[key]
        m = len(q)
        for f, x in ((key[0], q), (key[1], p)):
            rows.append(np.concatenate([np.full((m, 1), f), np.round(x.numpy().astype(np.float64) * 64)], 1))
        links.append(m)
    empty = Tracks(torch.zeros(0, dtype=torch.long), torch.zeros(0, 2), torch.zeros(0, dtype=torch.long), 0)
    if not rows:
        return empty
    allobs = np.concatenate(rows).astype(np.int64)  # [2M, 3]: frame, 64*u, 64*v (pairs' q then p, per edge)
    uniq, inv = _unique_rows(allobs)
    src, dst, off = [], [], 0
    for m in links:
        src.append(inv[off:off + m])
        dst.append(inv[off + m:off + 2 * m])
        off += 2 * m
    src, dst = np.concatenate(src), np.concatenate(dst)
    g = coo_matrix((np.ones(len(src)), (src, dst)), shape=(len(uniq), len(uniq)))
    _, label = connected_components(g, directed=False)
    frames = uniq[:, 0]
    n_obs = np.bincount(label)
    nf = int(frames.max()) + 1
    n_frames = np.bincount(np.unique(label * nf + frames) // nf, minlength=len(n_obs))  # distinct frames a component
    good = (n_obs == n_frames) & (n_obs >= min_len)  # no frame twice; long enough
    keep = good[label]
    new_id = np.cumsum(good) - 1
    return Tracks(torch.as_tensor(frames[keep], dtype=torch.long),
                  torch.as_tensor(uniq[keep, 1:] / 64.0, dtype=torch.float32),
                  torch.as_tensor(new_id[label[keep]], dtype=torch.long), int(good.sum()))


def _runs(ts: torch.Tensor):
    """Runs of equal values in ``ts`` [O] (track ids sorted so a track's observations are adjacent; not empty).
    -> (first [n] where each run begins, length [n])."""
    start = torch.ones(len(ts), dtype=torch.bool)
    start[1:] = ts[1:] != ts[:-1]
    first = torch.nonzero(start)[:, 0]
    return first, torch.diff(first, append=torch.tensor([len(ts)]))


def _same_track_pairs(ts: torch.Tensor):
    """Every pair (a, b), a < b, of positions in ``ts`` (track ids sorted so a track's observations are adjacent)
    that belong to one track, by offset b - a = 1, 2, ...  At offset k only the positions with k more of their
    track after them are looked at, so the cost is the number of pairs, not the longest track times every
    observation (a slow walk's tracks run through a hundred frames).  -> (a [P], b [P]) long."""
    A_, B_ = [torch.zeros(0, dtype=torch.long)], [torch.zeros(0, dtype=torch.long)]
    if len(ts) == 0:
        return A_[0], B_[0]
    first, length = _runs(ts)  # [n] where each track begins, its length
    run = torch.repeat_interleave(torch.arange(len(first)), length)  # [O] the run (track) of each position
    after = first[run] + length[run] - 1 - torch.arange(len(ts))  # [O] positions of its track after it
    a = torch.nonzero(after >= 1)[:, 0]
    k = 1
    while len(a):
        A_.append(a)
        B_.append(a + k)
        k += 1
        a = a[after[a] >= k]
    return torch.cat(A_), torch.cat(B_)


def triangulate_tracks(tracks: Tracks, c2w: torch.Tensor, Ks: torch.Tensor, frames, max_px: float = 3.0,
                       min_angle_deg: float = 1.0, return_inliers: bool = False, return_angle: bool = False):
    """Triangulate every track from its observations in the posed ``frames`` (float64, vectorised over tracks).

    First from the track's best-conditioned pair (the two rays furthest apart), then, with the observations that
    reproject within ``max_px`` of that point, the point nearest to all their rays (least squares: sum of
    (I - d d^T)).  A track is valid with >= 2 inliers in front of their cameras, spanning >= ``min_angle_deg``;
    an outlier in the best pair makes the track invalid rather than wrong.  c2w [N,4,4], Ks [N,3,3].
    -> X [n,3] (float32), valid [n] bool (and with ``return_inliers`` the inlier observations [O] bool, with
    ``return_angle`` each track's triangulation angle [n] in degrees, float32).
    """
    n = tracks.n
    X = torch.zeros(n, 3, dtype=torch.float64)
    if n == 0:
        return (X.float(), torch.zeros(0, dtype=torch.bool)) + ((torch.zeros(0, dtype=torch.bool),) if return_inliers
                                                               else ()) + ((torch.zeros(0),) if return_angle else ())
    c2w, Ks = c2w.detach().double(), Ks.double()
    use = torch.isin(tracks.frame, torch.as_tensor(list(frames), dtype=torch.long))
    f, uv, t = tracks.frame, tracks.uv.double(), tracks.track
    o, d = pixel_rays(uv, c2w[f], Ks[f])
    d = d / d.norm(dim=-1, keepdim=True)
    eye = torch.eye(3, dtype=torch.float64)

    def solve(mask):  # the point nearest (least squares) to the rays of the observations in mask, per track
        P = (eye - d[:, :, None] * d[:, None, :]) * mask[:, None, None]  # [O,3,3]
        A = torch.zeros(n, 3, 3, dtype=torch.float64).index_add_(0, t, P)
        b = torch.zeros(n, 3, dtype=torch.float64).index_add_(0, t, (P @ o[..., None])[..., 0])
        ok = torch.linalg.det(A) > 1e-12
        Xs = torch.zeros(n, 3, dtype=torch.float64)
        Xs[ok] = torch.linalg.solve(A[ok], b[ok])
        uv_hat, z = project(Xs[t], c2w[f], Ks[f])
        err = torch.where(z > 0, (uv_hat - uv).norm(dim=-1), torch.full_like(z, float("inf")))
        return Xs, ok, err

    # 1) each track's best-conditioned pair: the two posed observations whose rays are furthest apart
    order = torch.argsort(t, stable=True)  # observations grouped by track
    order = order[use[order]]  # only the posed ones can make a pair
    ts, ds_ = t[order], d[order]
    pa, pb = _same_track_pairs(ts)
    wide = (ds_[pa] * ds_[pb]).sum(-1)  # cosine: smaller = wider
    srt = torch.argsort(ts[pa].double() * 4.0 + (wide + 1.0), stable=True)  # by track, widest first
    first = torch.ones(len(srt), dtype=torch.bool)
    first[1:] = ts[pa[srt]][1:] != ts[pa[srt]][:-1]
    pa, pb = order[pa[srt][first]], order[pb[srt][first]]
    pair = torch.zeros_like(use)
    pair[pa], pair[pb] = True, True
    _, ok, err = solve(pair)
    # 2) the track's observations that agree with that pair's point, then the point from all of them
    use = use & (err < max_px)
    X, ok, err = solve(use)
    use = use & (err < max_px)
    cnt = torch.zeros(n, dtype=torch.long).index_add_(0, t, use.long())
    # triangulation angle: between the mean inlier ray direction and each inlier ray, the largest (x2 ~ spread)
    dm = torch.zeros(n, 3, dtype=torch.float64).index_add_(0, t, d * use[:, None])
    dm = dm / dm.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cosang = torch.where(use, (d * dm[t]).sum(-1), torch.ones_like(err))
    spread = torch.full((n,), 1.0, dtype=torch.float64).scatter_reduce(0, t, cosang, "amin")
    angle = 2 * torch.rad2deg(torch.acos(spread.clamp(-1, 1)))
    valid = ok & (cnt >= 2) & (angle >= min_angle_deg) & torch.isfinite(X).all(-1)
    return (X.float(), valid) + ((use,) if return_inliers else ()) + ((angle.float(),) if return_angle else ())


def multiview_residuals(tracks: Tracks, c2w: torch.Tensor, Ks: torch.Tensor, frames, min_views: int = 3,
                        inlier_px: float = 2.0, keep: bool = False) -> dict:
    """Leave-one-out multi-view residuals: for each frame k of ``frames``, its observations in tracks seen by >=
    ``min_views`` frames, reprojected from the points triangulated from the *other* frames only
    (:func:`triangulate_tracks` on the tracks through frame k, its best pair and inliers chosen without k).

    A pairwise check (epipolar error) can be passed by poses that are wrong in a way each pair agrees with
    (repetitive texture, a baseline of the wrong length); a point seen by three or more views cannot be placed
    for all of them at once by such poses.  -> {k: {"mv_obs", "mv_median_px", "mv_inlier_share"}} (share within
    ``inlier_px``; a frame without such observations gets mv_obs 0; "mv_tracked": its observations in such tracks,
    whether or not the other frames triangulate them; with ``keep`` also "residuals" [mv_obs], px).
    """
    frames = [int(k) for k in frames]
    c2w, Ks = c2w.detach().double(), Ks.double()
    use = torch.isin(tracks.frame, torch.as_tensor(frames, dtype=torch.long))
    views = torch.zeros(tracks.n, dtype=torch.long).index_add_(0, tracks.track, use.long())  # [n]
    out = {}
    for k in frames:
        mine = torch.zeros(tracks.n, dtype=torch.bool)
        mine[tracks.track[tracks.frame == k]] = True
        mine &= views >= min_views
        m = mine[tracks.track]  # observations of the tracks through frame k
        tracked = int((m & (tracks.frame == k)).sum())  # frame k's observations in them, triangulable or not
        new_id = torch.cumsum(mine.long(), 0) - 1
        sub = Tracks(tracks.frame[m], tracks.uv[m], new_id[tracks.track[m]], int(mine.sum()))
        X, valid = triangulate_tracks(sub, c2w, Ks, [j for j in frames if j != k])
        o = (sub.frame == k) & valid[sub.track]
        n = int(o.sum())
        rec = {"mv_obs": n, "mv_tracked": tracked}
        if n:
            uv, z = project(X.double()[sub.track[o]], c2w[k].expand(n, 4, 4), Ks[k].expand(n, 3, 3))
            r = torch.where(z > 0, (uv - sub.uv[o].double()).norm(dim=-1), torch.full_like(z, float("inf")))
            rec.update(mv_median_px=round(float(r.median()), 3),
                       mv_inlier_share=round(float((r < inlier_px).double().mean()), 3))
            if keep:
                rec["residuals"] = r
        out[k] = rec
    return out


MV_MIN_OBS = 10  # observations of 3-view tracks a frame needs for a multi-view verdict of its own


def multiview_check(recs: list, c2w, Ks, pairs: dict, cfg) -> list:
    """Judge the frames that passed the pairwise check again, as one reconstruction (:func:`multiview_residuals`
    over tracks of every matched pair among them).

    The reconstruction is *inconsistent* when, over its frames, the median leave-one-out residual exceeds
    cfg.mv_max_median_px or the median inlier share is below cfg.mv_min_inlier_share: then no frame counts as
    registered (a wrong reconstruction is reported as failed), not even one with too few observations to be judged
    itself.  With fewer than 3 frames of MV_MIN_OBS such observations each, all their observations are judged
    together (measured on synth_weak with ``--matcher lightglue``: frames 7-9 passed their pairwise checks at 47
    deg with 11 such observations, none of them with 10 of its own; together they reproject 2.94 px, 18 % within
    2 px).  Where its frames have fewer than MV_MIN_OBS observations in 3-view tracks at all, triangulable or not,
    the reconstruction cannot be verified and fails too (with no parallax nothing triangulates, and
    :func:`chain_warnings` says so instead).  Otherwise a frame fails alone when its residual exceeds both
    cfg.mv_frame_px and 4x the reconstruction's median (with at least 3 frames judged); frames with fewer than
    MV_MIN_OBS such observations keep their pairwise verdict.
    recs: :func:`frame_quality` records (updated and returned).
    """
    ok = [r["frame"] for r in recs if r["registered"]]
    if not cfg.mv_check or len(ok) < 3:
        return recs
    edges = [k for k in pairs if k[0] in ok and k[1] in ok]
    c2w = torch.nan_to_num(c2w.detach().double())
    mv = multiview_residuals(build_tracks(pairs, edges), c2w, torch.as_tensor(np.asarray(Ks)), ok, keep=True)
    pooled = torch.cat([mv[k].pop("residuals") for k in ok if "residuals" in mv[k]] + [torch.zeros(0).double()])
    judged = [k for k in ok if mv[k]["mv_obs"] >= MV_MIN_OBS]
    for r in recs:
        r.update(mv.get(r["frame"], {}))
    tracked = sum(mv[k]["mv_tracked"] for k in ok)
    unverified = tracked < MV_MIN_OBS  # the frames hardly share a 3-view track at all
    if len(judged) >= 3:
        med = float(np.median([mv[k]["mv_median_px"] for k in judged]))
        share = float(np.median([mv[k]["mv_inlier_share"] for k in judged]))
    elif len(pooled) >= MV_MIN_OBS:  # too few frames with a verdict of their own: all their observations together
        med, share = float(pooled.median()), float((pooled < 2.0).double().mean())
    elif not unverified:  # tracked, but nothing to triangulate from (no parallax): chain_warnings says so
        return recs
    else:
        med, share = 0.0, 1.0
    bad = med > cfg.mv_max_median_px or share < cfg.mv_min_inlier_share
    for r in recs:
        if not r["registered"]:
            continue
        if unverified:
            r.update(registered=False, reason=f"the reconstruction cannot be verified as one: its {len(ok)} frames "
                                              f"share only {tracked} observations of tracks seen in 3 or more of "
                                              f"them (< {MV_MIN_OBS}); too little matched in common")
        elif bad:  # an inconsistent reconstruction fails every frame of it, judged by its tracks or not
            r.update(registered=False, reason=f"the reconstruction is multi-view inconsistent: its frames' tracks "
                                              f"reproject {med:.2f} px (median; > {cfg.mv_max_median_px}) from points "
                                              f"triangulated from the other frames, {100 * share:.0f} % within 2 px "
                                              f"(min {100 * cfg.mv_min_inlier_share:.0f} %)")
        elif len(judged) >= 3 and r["frame"] in judged and r["mv_median_px"] > max(cfg.mv_frame_px, 4 * med):
            r.update(registered=False, reason=f"multi-view inconsistent: its tracks reproject "
                                              f"{r['mv_median_px']:.2f} px (median) from points triangulated from "
                                              f"the other frames (> {cfg.mv_frame_px} px and 4x the run's "
                                              f"{med:.2f} px)")
    return recs


def tracks_across(tracks: Tracks, use: torch.Tensor, frames: list) -> dict:
    """For each inner frame j of ``frames`` (sorted), how many tracks have an observation (of those in ``use`` [O]
    bool) in a frame of ``frames`` before j and one after it.  -> {j: count}."""
    f = sorted(int(k) for k in frames)
    use = use & torch.isin(tracks.frame, torch.as_tensor(f, dtype=torch.long))
    fr, t = tracks.frame[use].numpy(), tracks.track[use].numpy()
    lo, hi = np.full(tracks.n, np.iinfo(np.int64).max), np.full(tracks.n, -1)
    np.minimum.at(lo, t, fr)
    np.maximum.at(hi, t, fr)
    return {j: int(((lo < j) & (hi > j)).sum()) for j in f[1:-1]}


SCALE_MIN_SPANNING = 30  # tracks triangulated on both sides of a frame that a verdict on their scales needs


def side_scale(tracks: Tracks, c2w: torch.Tensor, Ks: torch.Tensor, ok: list, j: int, max_px: float = 3.0,
               min_angle_deg: float = 1.0, window: int = 0):
    """The scale of the frames after registered frame j relative to those before it, as the tracks see it: each
    track seen both before and after j is triangulated twice, from the registered frames ``ok`` up to j and from j
    on (:func:`triangulate_tracks`, ``max_px``, ``min_angle_deg``), and its two distances from camera j compared.
    Frames after j at s times their true spacing from camera j put every such point s times as far: the median
    log ratio is log s.  ``window`` > 0: each side only its ``window`` registered frames nearest j (and j), so that
    a part of the reconstruction that is wrong in another way, far from j, does not enter j's verdict.  -> (median
    log ratio, its standard error from the MAD, tracks used), or None with fewer than SCALE_MIN_SPANNING tracks
    triangulated on both sides (measured: 12 tracks read a correct cut of synth_walk_start at seed 1032 as 0.88,
    the truth 1.01).  ok sorted; c2w [N,4,4], Ks [N,3,3] float64."""
    i = ok.index(j)
    before = ok[max(0, i - window):i + 1] if window > 0 else ok[:i + 1]
    after = ok[i:i + window + 1] if window > 0 else ok[i:]
    f = tracks.frame
    side_a = torch.isin(f, torch.as_tensor(before[:-1], dtype=torch.long))
    side_b = torch.isin(f, torch.as_tensor(after[1:], dtype=torch.long))
    n_before = torch.zeros(tracks.n, dtype=torch.long).index_add_(0, tracks.track, side_a.long())
    n_after = torch.zeros(tracks.n, dtype=torch.long).index_add_(0, tracks.track, side_b.long())
    mine = (n_before > 0) & (n_after > 0)  # [n] the tracks that span j
    if int(mine.sum()) < SCALE_MIN_SPANNING:
        return None
    m = mine[tracks.track]
    sub = Tracks(f[m], tracks.uv[m], (torch.cumsum(mine.long(), 0) - 1)[tracks.track[m]], int(mine.sum()))
    Xa, va = triangulate_tracks(sub, c2w, Ks, before, max_px, min_angle_deg)
    Xb, vb = triangulate_tracks(sub, c2w, Ks, after, max_px, min_angle_deg)
    v = va & vb
    if int(v.sum()) < SCALE_MIN_SPANNING:
        return None
    Cj = c2w[j, :3, 3]
    r = torch.log((Xb[v].double() - Cj).norm(dim=-1) / (Xa[v].double() - Cj).norm(dim=-1).clamp_min(1e-12))
    med = float(r.median())
    se = 1.4826 * 1.2533 * float((r - med).abs().median()) / math.sqrt(len(r))  # the median's, from the MAD
    return med, se, int(v.sum())


SCALE_WINDOW = 10  # registered frames on each side of a frame whose tracks judge its two sides' scales


def scale_check(recs: list, c2w, Ks, pairs: dict, edges: list, min_tracks: int, max_px: float = 3.0,
                max_ratio: float = 0.0) -> list:
    """Is the reconstruction one scale?  Where fewer than ``min_tracks`` tracks are seen both before and after a
    registered frame j, every point lies on one side of it: the frames before and after j share camera j alone, and
    a shared camera fixes rotation and position but not scale, so the two sides can differ in scale by any factor
    without any match, epipolar or multi-view residual seeing it.  Where tracks do span j, ``max_ratio`` (> 1)
    compares the two sides' scales (:func:`side_scale`): more than that factor apart, and by more than 4 standard
    errors, j splits the reconstruction too.  The tracks are those of the optimisation's ``edges``, triangulated
    from the registered frames (observations within ``max_px``).  The longest stretch between such frames stays
    registered (the earlier one on a tie), the other frames do not.

    Measured on the held-out synth_light at seed 808 (exposure falling along a free path): 30 of 30 passed every
    other check at 10.5 deg, each side right to 0.02 deg a step but the steps after frame 17 at 0.37 of their true
    length; no track spans frame 17, while on every other run kept from the suite and its held-out seeds at least
    10 span every frame.  A break where tracks do span passed every check: the steps after the middle frame of
    synth_orbit, synth_video, synth_walk_start set to half their length left >= 345 tracks spanning it within 3 px
    and moved the multi-view median by <= 0.8 px.  :func:`side_scale` (SCALE_WINDOW frames a side, at least
    SCALE_MIN_SPANNING tracks) reads a break of 0.8 back as 0.798-0.802 (75-5053 standard errors) on every run kept
    from the suite (E6), its real held-out cases and its seeds + 1000, while the worst cut of any of those runs sits
    within 1.6 % of one scale (0.984-1.014).  With 5 frames a side a slow walk's local jitter (a 300-frame walk,
    mid-run: 1.14 at a cut whose true ratio was 1.15) split it seven times: jitter of steps far shorter than the
    scene's depth, not a broken scale.  recs: :func:`frame_quality` records (updated and returned)."""
    ok = sorted(r["frame"] for r in recs if r["registered"])
    if (min_tracks <= 0 and max_ratio <= 1) or len(ok) < 3:
        return recs
    T = build_tracks(pairs, [e for e in edges if e[0] in ok and e[1] in ok])
    if T.n == 0:
        return recs
    c2w, Ks = torch.nan_to_num(c2w.detach().double()), torch.as_tensor(np.asarray(Ks)).double()
    why = {}
    if min_tracks > 0:
        _, valid, inl = triangulate_tracks(T, c2w, Ks, ok, max_px, min_angle_deg=0.0, return_inliers=True)
        for j, n in tracks_across(T, valid[T.track] & inl, ok).items():
            if n < min_tracks:
                why[j] = (f"fewer than {min_tracks} tracks are seen both before and after frame {j}, so the frames on "
                          f"either side of it can differ in scale by any factor (--set scale_min_tracks=0 keeps them)")
    if max_ratio > 1:
        order = torch.argsort(T.frame, stable=True)  # observations by frame: each cut reads only its window's
        by_frame = T.frame[order]
        for n, j in enumerate(ok[1:-1], 1):
            if j in why:
                continue
            lo, hi = ok[max(0, n - SCALE_WINDOW)], ok[min(len(ok) - 1, n + SCALE_WINDOW)]
            sel = torch.sort(order[torch.searchsorted(by_frame, lo):torch.searchsorted(by_frame, hi, right=True)])[0]
            W = Tracks(T.frame[sel], T.uv[sel], T.track[sel], T.n)  # the same tracks, seen in the window only
            s = side_scale(W, c2w, Ks, ok, j, max_px, window=SCALE_WINDOW)
            if s is not None and abs(s[0]) > math.log(max_ratio) and abs(s[0]) > 4 * s[1]:
                why[j] = (f"the {s[2]} tracks seen both before and after frame {j} put the frames after it at "
                          f"{math.exp(s[0]):.3f}x the scale of those before it (median; more than {max_ratio:g}x "
                          f"apart: a broken scale, or frames beside it that fit no scale) (--set scale_max_ratio=0 "
                          f"keeps them)")
    if not why:
        return recs
    bounds = [ok[0]] + sorted(why) + [ok[-1]]
    parts = [[k for k in ok if a <= k <= b] for a, b in zip(bounds[:-1], bounds[1:])]
    main = parts[max(range(len(parts)), key=lambda i: (len(parts[i]), -i))]
    for r in recs:
        k = r["frame"]
        if r["registered"] and k not in main:
            j = main[-1] if k > main[-1] else main[0]  # the main stretch's end on k's side
            part = next(x for x in parts if k in x and x is not main)
            r.update(registered=False, part=[x for x in part if x not in main],
                     reason=f"not tied in scale to the main reconstruction (frames {_span(main)}): {why[j]}")
    return recs


def huber(r: torch.Tensor, delta: float) -> torch.Tensor:
    """Huber's robust cost of residual norms r (pixels): r^2 / 2 below delta, delta (r - delta / 2) above."""
    return torch.where(r < delta, 0.5 * r**2, delta * (r - 0.5 * delta))


def sparse_ba_loss(X: torch.Tensor, tracks: Tracks, obs: torch.Tensor, c2w: torch.Tensor, Ks: torch.Tensor,
                   delta: float = 1.0) -> torch.Tensor:
    """Classical bundle adjustment as one more loss: mean Huber of |pi(X_t, P_f, K_f) - x_o| over observations
    ``obs`` [S] (indices into ``tracks``).  X [n,3] points, c2w [S,4,4] and Ks [S,3,3] the observing frames'.
    Gradients reach the points and the poses; no depth from the field is involved."""
    uv_hat, z = project(X[tracks.track[obs]], c2w, Ks)
    r = (uv_hat - tracks.uv[obs]).norm(dim=-1)
    r = torch.where(z > 1e-6, r, torch.zeros_like(r))  # a point behind a camera gives no gradient
    return huber(r, delta).mean()


def track_noise_px(tracks: Tracks, c2w: torch.Tensor, Ks: torch.Tensor, frames, max_px: float = 3.0,
                   min_angle_deg: float = 1.0) -> float:
    """The tracks' measurement noise, estimated: the median reprojection error (px) of the inlier observations of
    the tracks triangulated from ``frames`` (:func:`triangulate_tracks`).  ~0.08 px on the synthetic scenes,
    0.26 px on fern's foliage: robust thresholds in units of it adapt to how well a sequence matches."""
    X, valid, inl = triangulate_tracks(tracks, c2w, Ks, frames, max_px, min_angle_deg, return_inliers=True)
    o = valid[tracks.track] & inl
    if not o.any():
        return float(max_px)
    f = tracks.frame[o]
    uv, _ = project(X.double()[tracks.track[o]], c2w.detach().double()[f], Ks.double()[f])
    return float((uv - tracks.uv[o].double()).norm(dim=-1).median())


def track_cost(tracks: Tracks, c2w: torch.Tensor, Ks: torch.Tensor, frames, delta: float, max_px: float = 3.0,
               min_angle_deg: float = 1.0, obs: torch.Tensor | None = None, points=None):
    """How well poses explain the tracks, comparably between two pose sets: every track triangulated from
    ``frames`` (:func:`triangulate_tracks`), then the Huber cost (``delta`` px) of the reprojection errors of its
    observations in ``frames`` (``obs`` [O] bool: only those; None: every one of a valid track).  The scale does
    not enter.  ``points``: the (X [n,3], valid [n]) an earlier call returned for the same poses, so that other
    observations are scored without triangulating again.  -> (cost, the observations of valid tracks [O] bool,
    (X, valid))."""
    if points is None:
        points = triangulate_tracks(tracks, c2w, Ks, frames, max_px, min_angle_deg)
    X, valid = points
    use = valid[tracks.track] & torch.isin(tracks.frame, torch.as_tensor(list(frames), dtype=torch.long))
    use = use if obs is None else use & obs
    f = tracks.frame[use]
    uv, z = project(X.double()[tracks.track[use]], c2w.detach().double()[f], Ks.double()[f])
    r = torch.where(z > 1e-6, (uv - tracks.uv[use].double()).norm(dim=-1), torch.full_like(z, 1e3))
    return float(huber(r, delta).sum()), use, points


def rotation_averaging(R0: dict, rel: dict, fixed: int, scale_deg: float = 2.0, iters: int = 30) -> dict:
    """Beyond the paper: the absolute rotations that best agree with relative ones, robustly (rotation averaging,
    as global SfM starts): minimise sum_e w_e rho(|log(R_ab^T R_a^T R_b)|) over the frames' rotations, rho
    Cauchy's, by iteratively reweighted Gauss-Newton on R_k <- R_k exp(omega_k) from R0, frame ``fixed`` held.
    The scale is graduated, 16x ``scale_deg`` down to it (at most ``iters`` steps each): at the final scale alone a
    start that a wrong edge turned 15 deg could not leave (the edges that contradict it weigh 1/57 there).  Far
    from the incremental chain's history: a wrong relative rotation that a start once trusted is one vote among all
    the edges, and Cauchy's weight all but drops it.

    R0 {frame: [3,3]} the start, rel {(a, b): (R_ab [3,3] = R_a^T R_b, weight)}.  float64.  -> {frame: [3,3]}."""
    R = {k: torch.as_tensor(v, dtype=torch.float64).clone() for k, v in R0.items()}
    free = [k for k in sorted(R) if k != fixed]
    E = [(a, b, m, w) for (a, b), (m, w) in rel.items() if a in R and b in R]
    if not free or not E:
        return R
    order = sorted(R)
    pos = {k: n for n, k in enumerate(order)}
    Rs = torch.stack([R[k] for k in order])  # [F,3,3]
    a = torch.tensor([pos[e[0]] for e in E])
    b = torch.tensor([pos[e[1]] for e in E])
    M = torch.stack([torch.as_tensor(e[2], dtype=torch.float64) for e in E])  # [E,3,3]
    w0 = torch.tensor([float(e[3]) for e in E], dtype=torch.float64)
    F, eye = len(order), torch.eye(3, dtype=torch.float64)
    mov = torch.ones(F, dtype=torch.bool)
    mov[pos[fixed]] = False
    for c in [np.radians(scale_deg) * 2.0**k for k in (4, 3, 2, 1, 0)]:
        for _ in range(iters):
            Q = Rs[a].transpose(1, 2) @ Rs[b]  # [E,3,3]
            r = so3_log(M.transpose(1, 2) @ Q)  # [E,3]; the update moves it by omega_b - Q^T omega_a
            wr = w0 / (1.0 + (r.norm(dim=-1) / c) ** 2)  # [E]
            H = torch.zeros(F, F, 3, 3, dtype=torch.float64)
            g = torch.zeros(F, 3, dtype=torch.float64)
            g.index_add_(0, b, wr[:, None] * r)
            g.index_add_(0, a, -wr[:, None] * (Q @ r[..., None])[..., 0])
            Ie = wr[:, None, None] * eye
            H.index_put_((b, b), Ie, accumulate=True)
            H.index_put_((a, a), Ie, accumulate=True)
            H.index_put_((a, b), -wr[:, None, None] * Q, accumulate=True)
            H.index_put_((b, a), -wr[:, None, None] * Q.transpose(1, 2), accumulate=True)
            H = H[mov][:, mov].permute(0, 2, 1, 3).reshape(3 * len(free), 3 * len(free))
            dx = -torch.linalg.solve(H + 1e-9 * torch.eye(len(H), dtype=torch.float64), g[mov].reshape(-1))
            Rs[mov] = Rs[mov] @ so3_exp(dx.reshape(-1, 3))
            if float(dx.abs().max()) < 1e-10:
                break
    return {k: Rs[pos[k]] for k in order}


def projection_jacobians(X: torch.Tensor, c2w: torch.Tensor, K: torch.Tensor):
    """Pinhole projection of world points and its Jacobians, the textbook way (no autograd).

    X [O,3], c2w [O,4,4], K [O,3,3] (zero skew) -> uv [O,2], z [O], J_pose [O,2,6], J_X [O,2,3].  The pose
    Jacobian is for the update c2w <- c2w @ exp(xi) of :func:`compose_update`, xi = (rho, omega): the camera
    point x_c = R^T (X - C) moves by -rho - omega x x_c, so d x_c / d xi = [-I, [x_c]_x]; d x_c / d X = R^T.
    """
    R, C = c2w[:, :3, :3], c2w[:, :3, 3]
    xc = ((X - C)[:, None, :] @ R)[:, 0]  # [O,3] camera-frame points (R^T (X - C))
    z = xc[:, 2]
    zs = torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9))
    uv = (K[:, :2, :2] @ (xc[:, :2] / zs[:, None])[..., None])[..., 0] + K[:, :2, 2]
    dn = torch.zeros(len(X), 2, 3, dtype=X.dtype, device=X.device)  # d (x/z, y/z) / d x_c
    dn[:, 0, 0] = dn[:, 1, 1] = 1 / zs
    dn[:, :, 2] = -xc[:, :2] / zs[:, None] ** 2
    Jc = K[:, :2, :2] @ dn  # [O,2,3] d uv / d x_c
    eye = torch.eye(3, dtype=X.dtype, device=X.device).expand(len(X), 3, 3)
    J_pose = Jc @ torch.cat([-eye, skew(xc)], -1)  # [O,2,6]
    J_X = Jc @ R.transpose(1, 2)  # [O,2,3]
    return uv, z, J_pose, J_X


def _pose_couplings(t: torch.Tensor, var: torch.Tensor, max_pairs: int = 1 << 18) -> list:
    """Where the Schur complement couples two poses: every ordered pair of observations of one track (each with
    itself included), both of moving frames (``var`` [O]).  The moving observations are grouped by track and the
    tracks by length L, so that each group's L x L blocks come from one batched matrix product (a slow walk's
    tracks run through a hundred frames: millions of pairs).  t [O] track ids -> [obs [B, L] long], each chunk
    at most ``max_pairs`` pairs (B L^2)."""
    o = torch.nonzero(var)[:, 0]
    o = o[torch.argsort(t[o], stable=True)]
    if len(o) == 0:
        return []
    ts = t[o]
    first, length = _runs(ts)
    out = []
    for L in torch.unique(length).tolist():
        idx = o[first[length == L][:, None] + torch.arange(L)]  # [B, L] the observations of its tracks
        per = max(1, max_pairs // (L * L))
        out += [idx[k:k + per] for k in range(0, len(idx), per)]
    return out


def _normal_equations(r, front, Jp, Jx, c, var, t, nF: int, nX: int, delta: float):
    """Gauss-Newton blocks of the Huber reprojection cost (IRLS weights): r [O,2] residuals, front [O] bool, Jp
    [O,2,6], Jx [O,2,3]; c [O] each observation's pose column (var [O]: not the gauge frame), t [O] its track.
    -> g_p [nF,6], g_x [nX,3], H_pp [nF,6,6], H_xx [nX,3,3], H_px [O,6,3] (pose of o's frame, o's point)."""
    n = r.norm(dim=-1)
    w = torch.where(n < delta, torch.ones_like(n), delta / n) * front  # IRLS weights of the Huber cost [O]
    Jpw, Jxw = Jp * w[:, None, None], Jx * w[:, None, None]
    g_p = torch.zeros(nF, 6, dtype=r.dtype).index_add_(0, c[var], (Jpw.transpose(1, 2) @ r[..., None])[var, :, 0])
    g_x = torch.zeros(nX, 3, dtype=r.dtype).index_add_(0, t, (Jxw.transpose(1, 2) @ r[..., None])[..., 0])
    H_pp = torch.zeros(nF, 6, 6, dtype=r.dtype).index_add_(0, c[var], (Jpw.transpose(1, 2) @ Jp)[var])
    H_xx = torch.zeros(nX, 3, 3, dtype=r.dtype).index_add_(0, t, Jxw.transpose(1, 2) @ Jx)
    return g_p, g_x, H_pp, H_xx, Jpw.transpose(1, 2) @ Jx


def _reduced_camera_system(H_pp, H_xx, H_px, lam: float, c, t, blocks: list, nF: int):
    """The points eliminated (Schur complement; each point's 3x3 block inverted on its own), with Levenberg-
    Marquardt damping ``lam``; ``blocks`` the tracks' observations as :func:`_pose_couplings` groups them.
    -> S [6nF,6nF] the reduced camera matrix, Hxi [nX,3,3] the damped points' inverse blocks, Y [O,6,3] =
    H_px Hxi (for the right-hand side and the points' back-substitution)."""
    Dp = torch.diag_embed(H_pp.diagonal(dim1=1, dim2=2) * lam + 1e-9)
    Hxi = torch.linalg.inv(H_xx + torch.diag_embed(H_xx.diagonal(dim1=1, dim2=2) * lam + 1e-9))  # [n,3,3]
    Y = H_px @ Hxi[t]  # [O,6,3]
    S = torch.zeros(nF * nF, 6, 6, dtype=H_pp.dtype)
    for idx in blocks:  # a track's observations l, m couple poses c_l, c_m by -Y_l H_m^T
        B, L = idx.shape
        YH = -(Y[idx].reshape(B, 6 * L, 3) @ H_px[idx].reshape(B, 6 * L, 3).transpose(1, 2))  # [B, 6L, 6L]
        at = (c[idx][:, :, None] * nF + c[idx][:, None, :]).reshape(-1)  # [B L L]
        S.index_add_(0, at, YH.view(B, L, 6, L, 6).transpose(2, 3).reshape(-1, 6, 6))
    S = S.view(nF, nF, 6, 6)
    S[range(nF), range(nF)] += H_pp + Dp
    return S.permute(0, 2, 1, 3).reshape(6 * nF, 6 * nF), Hxi, Y


def bundle_adjust(tracks: Tracks, obs: torch.Tensor, X: torch.Tensor, c2w: torch.Tensor, Ks: torch.Tensor,
                  fixed: int, iters: int = 100, delta: float = 1.0, still_deg: float = 0.0, still_steps: int = 3,
                  hold_rotations: bool = False):
    """Classical sparse bundle adjustment, run to convergence: Levenberg-Marquardt on the Huber cost of the
    reprojection errors of observations ``obs`` [O] bool (of ``tracks``), over the poses of the frames they see
    (but ``fixed``, the gauge) and their tracks' points X [n,3], with the points eliminated by the Schur complement
    (each point's 3x3 block is inverted on its own; only the 6F x 6F reduced camera system is solved).

    Adam on a sampled loss (``sparse_ba_loss``) gets near such a minimum; on the development suite it stopped
    0.1-1.2 deg short of it, which this closes.  The scale stays free (a null direction the damping leaves alone).
    It stops when no damping lowers the cost, when the cost's relative gain is below 1e-7, after ``iters`` steps,
    or (``still_deg`` > 0) after ``still_steps`` accepted steps in a row, each taken at the first damping tried,
    that moved no pose by more than ``still_deg`` degrees (its turn, or its centre's shift over the points'
    median depth): the Huber cost keeps gaining a little long after the poses stopped moving.
    ``hold_rotations``: only the centres and the points move (the reduced system's translation rows alone: with
    the rotations given, the same Schur complement restricted to them).
    float64 throughout.  c2w [N,4,4], Ks [N,3,3] -> (c2w [N,4,4] with the observing frames moved, X [n,3], info).
    """
    t0 = time.perf_counter()
    c2w, Ks, X = c2w.detach().double().clone(), Ks.double(), X.detach().double().clone()
    f, t, uv = tracks.frame[obs], tracks.track[obs], tracks.uv[obs].double()
    frames = sorted(set(f.tolist()) - {fixed})
    col = torch.full((len(c2w),), -1, dtype=torch.long)
    col[frames] = torch.arange(len(frames))
    c, var, nF = col[f], col[f] >= 0, len(frames)  # each observation's pose block (-1: the gauge frame)
    if nF == 0:  # nothing but the gauge frame observed: nothing to solve
        return c2w, X, {"obs": int(len(t)), "tracks": int(len(torch.unique(t))), "frames": int(len(t) > 0),
                        "steps": 0, "cost": [0.0, 0.0], "median_px": [0.0, 0.0], "seconds": 0.0,
                        "stopped": "nothing to solve"}
    blocks = _pose_couplings(t, var)
    rho = (torch.arange(nF)[:, None] * 6 + torch.arange(3)).reshape(-1)  # the translation rows, for hold_rotations

    def residuals(c2w, X):
        uv_hat, z, Jp, Jx = projection_jacobians(X[t], c2w[f], Ks[f])
        r = torch.where((z > 1e-6)[:, None], uv_hat - uv, torch.full_like(uv, 1e3))  # behind: a large constant
        return r, z > 1e-6, Jp, Jx

    def cost(r):
        return float(huber(r.norm(dim=-1), delta).sum())

    r, front, Jp, Jx = residuals(c2w, X)
    cost0 = c0 = cost(r)
    med0, lam, steps, still, why = float(r.norm(dim=-1).median()), 1e-3, 0, 0, "iterations"
    depth = float((X[t] - c2w[f, :3, 3]).norm(dim=-1).median())  # the points' median distance, for centre shifts
    for _ in range(iters):
        g_p, g_x, H_pp, H_xx, H_px = _normal_equations(r, front, Jp, Jx, c, var, t, nF, len(X), delta)
        for tried in range(12):  # damping: raise lambda until a step lowers the cost
            S, Hxi, Y = _reduced_camera_system(H_pp, H_xx, H_px, lam, c, t, blocks, nF)
            b = g_p - torch.zeros(nF, 6, dtype=X.dtype).index_add_(0, c[var], (Y @ g_x[t][..., None])[var, :, 0])
            if hold_rotations:  # the translation rows (rho of each pose's xi) alone
                dp = torch.zeros(nF, 6, dtype=X.dtype)
                dp[:, :3] = -torch.linalg.solve(S[rho][:, rho], b.reshape(-1)[rho]).view(nF, 3)
            else:
                dp = -torch.linalg.solve(S, b.reshape(-1)).view(nF, 6)
            Bdp = torch.zeros(len(X), 3, dtype=X.dtype).index_add_(
                0, t[var], (H_px[var].transpose(1, 2) @ dp[c[var]][..., None])[..., 0])
            dx = -(Hxi @ (g_x + Bdp)[..., None])[..., 0]
            c2w_new = c2w.clone()
            c2w_new[frames] = compose_update(c2w[frames], dp)
            r_new, front_new, Jp_new, Jx_new = residuals(c2w_new, X + dx)
            c_new = cost(r_new)
            if c_new < c0:
                first = tried == 0  # taken at the damping the last step left
                break
            lam *= 4
        if c_new >= c0:
            why = "no descent"
            break  # no damping finds a lower cost: converged
        shift = (c2w_new[frames, :3, 3] - c2w[frames, :3, 3]).norm(dim=-1) / max(depth, 1e-12)  # [F] rad
        moved = float(torch.rad2deg(torch.maximum(dp[:, 3:].norm(dim=-1), shift)).max())  # this step's largest
        still = still + 1 if first and moved <= still_deg else 0
        gain, c2w, X, r, front, Jp, Jx, c0 = c0 - c_new, c2w_new, X + dx, r_new, front_new, Jp_new, Jx_new, c_new
        lam, steps = max(lam / 3, 1e-7), steps + 1
        if gain < 1e-7 * c0 or (still_deg > 0 and still >= still_steps):
            why = "gain" if gain < 1e-7 * c0 else "still"
            break
    med = float(r.norm(dim=-1).median())
    info = {"obs": int(len(t)), "tracks": int(len(torch.unique(t))), "frames": nF + 1, "steps": steps,
            "cost": [round(cost0, 3), round(c0, 3)], "median_px": [round(med0, 4), round(med, 4)],
            "seconds": round(time.perf_counter() - t0, 2), "stopped": why}
    return c2w, X, info


def pose_covariance(tracks: Tracks, obs: torch.Tensor, X: torch.Tensor, c2w: torch.Tensor, Ks: torch.Tensor,
                    fixed: int, sigma_px: float, delta: float = 1e9):
    """How well the observations fix the poses, at a bundle adjustment's minimum: the covariance
    sigma^2 (J^T W J)^-1 of the pose updates xi = (rho, omega) of :func:`compose_update`, the points eliminated
    (the same Schur complement :func:`bundle_adjust` solves, undamped), the gauge frame ``fixed`` held.

    The free scale is pinned: its null direction (every centre moving away from the gauge frame's) is given the
    system's mean curvature.  That direction turns no camera, so no rotation's variance depends on how it is
    pinned; a direction the data leaves loose for another reason (a pure pan's positions, a thin baseline) stays
    loose and shows as a large variance.  ``sigma_px``: the noise of one pixel coordinate; W: the Huber cost's
    IRLS weights at ``delta`` px.  float64.  -> (frames [F] the moving frames, cov [F, F, 6, 6])."""
    c2w, Ks, X = c2w.detach().double(), Ks.double(), X.detach().double()
    f, t, uv = tracks.frame[obs], tracks.track[obs], tracks.uv[obs].double()
    frames = sorted(set(f.tolist()) - {fixed})
    nF = len(frames)
    if nF == 0:
        return frames, torch.zeros(0, 0, 6, 6, dtype=torch.float64)
    col = torch.full((len(c2w),), -1, dtype=torch.long)
    col[frames] = torch.arange(nF)
    c, var = col[f], col[f] >= 0
    blocks = _pose_couplings(t, var)
    uv_hat, z, Jp, Jx = projection_jacobians(X[t], c2w[f], Ks[f])
    front = z > 1e-6
    r = torch.where(front[:, None], uv_hat - uv, torch.zeros_like(uv))
    _, _, H_pp, H_xx, H_px = _normal_equations(r, front, Jp, Jx, c, var, t, nF, len(X), delta)
    S, _, _ = _reduced_camera_system(H_pp, H_xx, H_px, 0.0, c, t, blocks, nF)
    R, C = c2w[frames, :3, :3], c2w[frames, :3, 3]
    scale = torch.zeros(nF, 6, dtype=torch.float64)
    scale[:, :3] = ((C - c2w[fixed, :3, 3])[:, None, :] @ R)[:, 0]  # rho of the centres moving away: R^T (C - C_g)
    n = scale.reshape(-1) / scale.norm().clamp_min(1e-12)
    S = S + S.diagonal().mean() * torch.outer(n, n)
    try:
        cov = sigma_px ** 2 * torch.linalg.inv(S)
    except torch.linalg.LinAlgError:  # some pose not fixed at all (no observation constrains it): no verdict
        cov = torch.full_like(S, float("nan"))
    return frames, cov.view(nF, 6, nF, 6).permute(0, 2, 1, 3)


def rotation_sd_deg(frames: list, cov: torch.Tensor, c2w: torch.Tensor, chain: list, fixed: int) -> dict:
    """Per frame of ``chain`` (sorted frame indices): the 1-sigma of its rotation along its loosest axis (deg),
    relative to the gauge frame ``fixed`` (``rot_sd_deg``, 0 for the gauge frame itself: how far the chain's error
    can grow from there) and to the frame before it in ``chain`` (``rel_rot_sd_deg``: one link).  The relative
    rotation R_a^T R_b of updated poses is R_ab exp(omega_b - R_ab^T omega_a), to first order.  A frame that
    nothing observed (not in ``frames``, not the gauge), or a covariance that could not be formed, gives None:
    no bound, never a zero that reads as certainty.  frames, cov as :func:`pose_covariance` returns them; c2w
    [N,4,4].  -> {frame: {"rot_sd_deg", "rel_rot_sd_deg" (absent for the first)}}."""
    c2w = c2w.detach().double()
    at = {k: i for i, k in enumerate(frames)}
    zero = torch.zeros(3, 3, dtype=torch.float64)
    nan = torch.full((3, 3), float("nan"), dtype=torch.float64)

    def block(a, b):  # the rotations' covariance block (omega_a, omega_b)
        if a == fixed or b == fixed:
            return zero if (a in at or a == fixed) and (b in at or b == fixed) else nan
        return cov[at[a], at[b], 3:, 3:] if a in at and b in at else nan

    def sd(M):
        if not torch.isfinite(M).all():
            return None
        return round(float(torch.rad2deg(torch.linalg.eigvalsh(M).clamp_min(0).max().sqrt())), 4)

    out = {}
    for i, b in enumerate(chain):
        out[int(b)] = {"rot_sd_deg": sd(block(b, b))}
        if i:
            a = chain[i - 1]
            A = -(c2w[a, :3, :3].T @ c2w[b, :3, :3]).T  # d(relative) / d omega_a = -R_ab^T
            M = A @ block(a, a) @ A.T + block(b, b) + A @ block(a, b) + block(b, a) @ A.T
            out[int(b)]["rel_rot_sd_deg"] = sd(M)
    return out


def centre_sd(frames: list, cov: torch.Tensor, c2w: torch.Tensor, chain: list, fixed: int, depth: float) -> dict:
    """Per frame of ``chain`` but the first: the 1-sigma of its centre relative to the frame before it in ``chain``,
    along the loosest axis, as a share of ``depth`` (the points' median distance from the cameras): how firmly the
    tracks fix one step's position.  A camera that only turned (a pan, a pause) still has its position fixed by
    points triangulated from other frames; nothing fixes it where no point is.  The centre of c2w exp(xi) moves by
    R rho to first order, so C_b - C_a has covariance R_b S_bb R_b^T + R_a S_aa R_a^T - R_a S_ab R_b^T - R_b S_ba
    R_a^T.  A frame that nothing observed, or a covariance that could not be formed, gives None.  frames, cov as
    :func:`pose_covariance` returns them; c2w [N,4,4].  -> {frame: share or None}."""
    c2w = c2w.detach().double()
    at = {k: i for i, k in enumerate(frames)}
    zero, nan = torch.zeros(3, 3, dtype=torch.float64), torch.full((3, 3), float("nan"), dtype=torch.float64)

    def block(a, b):  # Cov(C_a, C_b), world axes
        if (a not in at and a != fixed) or (b not in at and b != fixed):
            return nan
        if a == fixed or b == fixed:
            return zero
        return c2w[a, :3, :3] @ cov[at[a], at[b], :3, :3] @ c2w[b, :3, :3].T

    out = {}
    for a, b in zip(chain[:-1], chain[1:]):
        M = block(a, a) + block(b, b) - block(a, b) - block(b, a)
        ok = bool(torch.isfinite(M).all()) and depth > 0
        out[int(b)] = round(float(torch.linalg.eigvalsh(M).clamp_min(0).max().sqrt()) / depth, 6) if ok else None
    return out


def pose_uncertainty(tracks: Tracks, c2w: torch.Tensor, Ks: torch.Tensor, frames: list, fixed: int, cfg) -> dict:
    """:func:`rotation_sd_deg` and :func:`centre_sd` of ``frames`` (sorted) under the tracks as the final BA
    (:meth:`Optimiser.lm_ba`) sees them: triangulated from ``frames`` with its inlier gate, its Huber threshold, the
    noise of a pixel coordinate estimated from their median reprojection error (:func:`track_noise_px`; a 2-D
    Gaussian's median radius is 1.177 sigma).  -> {frame: {"rot_sd_deg", "rel_rot_sd_deg", "rel_centre_sd"}}
    ("rel_centre_sd" for every frame but the first), {} when nothing is tracked."""
    if len(frames) < 2 or tracks.n == 0:
        return {}
    sigma = track_noise_px(tracks, c2w, Ks, frames, cfg.track_max_px, cfg.track_min_angle_deg)
    max_px = min(max(cfg.polish_inlier_sigma * sigma, 0.5), cfg.track_max_px)
    X, valid, inl = triangulate_tracks(tracks, c2w, Ks, frames, max_px, cfg.track_min_angle_deg, return_inliers=True)
    obs = valid[tracks.track] & inl
    moving, cov = pose_covariance(tracks, obs, X, c2w, Ks, fixed, sigma / 1.1774,
                                  max(cfg.polish_huber_sigma * sigma, 0.1))
    out = rotation_sd_deg(moving, cov, c2w, sorted(frames), fixed)
    f, t = tracks.frame[obs], tracks.track[obs]
    depth = float((X[t].double() - c2w[f, :3, 3].double()).norm(dim=-1).median()) if len(t) else 0.0
    for k, v in centre_sd(moving, cov, c2w, sorted(frames), fixed, depth).items():
        out[k]["rel_centre_sd"] = v
    return out


# =============================================================================================
# 4  Optimisation: init, tracking, window BA, global BA, post
# =============================================================================================


class Poses(nn.Module):
    """Camera poses as fixed bases with se(3) updates: c2w_k = base_k @ exp(xi_k).  base [N,4,4], xi [N,6]."""

    def __init__(self, n: int):
        super().__init__()
        self.register_buffer("base", torch.eye(4).repeat(n, 1, 1))
        self.xi = nn.Parameter(torch.zeros(n, 6))

    def forward(self, idx=None) -> torch.Tensor:
        """c2w [len(idx), 4, 4] (all frames when idx is None)."""
        if idx is None:
            return compose_update(self.base, self.xi)
        return compose_update(self.base[idx], self.xi[idx])

    @torch.no_grad()
    def fold(self):
        """Move the updates into the bases (keeps xi small between stages)."""
        self.base.copy_(self())
        self.xi.zero_()

    @torch.no_grad()
    def set(self, k: int, c2w: torch.Tensor):
        self.base[k] = c2w.to(self.base)
        self.xi[k] = 0


@dataclass
class Result:
    """What a run returns: a pose for every input frame, the field and the log."""

    c2w: np.ndarray  # [N, 4, 4] estimated camera-to-world, OpenCV axes, run units
    field: nn.Module
    log: list  # one dict per stage
    train: list  # frame indices used for training
    test: list  # held-out frame indices (posed by test-time tracking)
    box: SceneBox
    near: float
    far: float
    cfg: object
    edges: list  # (i, j, n_matches) used by the reprojection loss
    quality: list  # per frame: matches, epipolar residuals, registered (bool), reason (see frame_quality)
    warnings: list = dc_field(default_factory=list)  # chain_warnings of the registered frames
    keyframes: list | None = None  # the training frames that joined the chain (None: every one; choose_keyframes)
    parts: list = dc_field(default_factory=list)  # the other parts, each a model of its own axes and scale:
    # [(frames [n], c2w [n,4,4])] (Optimiser.solve_parts)

    @property
    def registered(self) -> list:
        """Indices of the frames whose registration passed the quality check."""
        return [r["frame"] for r in self.quality if r["registered"]]


def too_few_registered(registered: int, frames: int, n_init: int) -> bool:
    """Has the reconstruction failed as a whole?  Fewer than half of its ``frames`` (and than n_init + 1) passed
    the registration check: the run then exits 1 (``ctnerf-lite run``) and the suite reports it so."""
    return registered < max(n_init + 1, (frames + 1) // 2)


def split_frames(n: int, test_every: int):
    """Held-out frames are every test_every-th one counted from 1 (7, 15, ... for 8) so frame 0 trains."""
    test = [i for i in range(n) if test_every and (i + 1) % test_every == 0]
    return [i for i in range(n) if i not in test], test


DENSE_MIN_EIG = 1e-3  # the texture check of weak links' dense matches (:func:`ctnerf_lite.matchers.match_dense`)
JUDGED_BY_SIFT = ("dense",)  # matchers whose matches cannot judge a pose: with them the checks use SIFT matches


def _pair_tensors(q, p, c):
    """numpy matches -> float32 tensors (q [M,2], p [M,2], conf [M])."""
    return tuple(torch.as_tensor(np.asarray(a), dtype=torch.float32) for a in (q, p, c))


def _normalised(x: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [M,2] -> normalised image coordinates K^-1 [u v 1] (first two), [M,2]."""
    return (np.concatenate([x, np.ones((len(x), 1))], 1) @ np.linalg.inv(K).T)[:, :2]


ESSENTIAL_FITS = ((1.0, "USAC_MAGSAC"), (1.0, "USAC_ACCURATE"), (0.5, "USAC_MAGSAC"), (0.5, "USAC_ACCURATE"),
                  (0.25, "USAC_MAGSAC"), (0.25, "USAC_ACCURATE"))
"""The essential-matrix fits :func:`essential_init` chooses from: (threshold px, OpenCV USAC method)."""


def _essential_sampson_px(E: np.ndarray, a: np.ndarray, b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Sampson distance (px) of matches a <-> b [M,2] (one camera K) to essential matrix E.  -> [M]."""
    Ki = np.linalg.inv(K)
    F = Ki.T @ E @ Ki
    x1, x2 = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = (x2 * Fx1).sum(1)
    return np.abs(num) / np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2 + 1e-30)


def essential_init(q, p, K: np.ndarray, K2: np.ndarray | None = None):
    """Relative pose of camera 2 in camera 1's frame from matches: the essential matrix of :data:`ESSENTIAL_FITS`
    (OpenCV USAC at 1, 0.5 and 0.25 px) whose median Sampson error over all the matches is lowest, its pose the
    one that puts the 1 px inliers in front of both cameras.

    One fit at 1 px is not enough where the matches are far more precise than that: every model within 1 px of
    them is 'all inliers', and on a short baseline ahead at a near-plane the wrong one wins (measured on the start of a
    forward walk, synth_walk_start: pairs 0-6, 6-9, 9-13, 13-18 came out 2.2-3.6 deg and 78-85 deg off in
    rotation and baseline direction at a median 0.09-0.14 px, where the true poses sit at 0.05 px; the tighter
    fits find them, 0.02-0.05 deg and 1-2 deg off).  Over the development suite's first pairs the choice also
    halves the median rotation error on real data (lego_orbit 1.14 -> 0.35 deg, dtu_scan24 0.43 -> 0.28 deg).

    K: camera 1's intrinsics, K2 camera 2's (default K).  Returns (c2w_2 [4,4] with unit baseline, median
    triangulated depth in camera 1, inliers, the triangulated points [M,3] in camera 1's frame) or None.
    """
    import cv2

    if len(q) < 8:
        return None
    # q, p and K share the +0.5 pixel-centre convention; OpenCV's geometry needs only that they agree.  With two
    # cameras the points are normalised by their own K and the thresholds by the mean focal length.
    a, b = np.ascontiguousarray(q, np.float64), np.ascontiguousarray(p, np.float64)
    if K2 is not None and not np.allclose(K, K2):
        f = float(np.mean([K[0, 0], K[1, 1], K2[0, 0], K2[1, 1]]))
        a, b = _normalised(a, K) * f, _normalised(b, K2) * f
        K = np.array([[f, 0, 0], [0, f, 0], [0, 0, 1.0]])
    best = None
    for px, method in ESSENTIAL_FITS:
        try:
            E, _ = cv2.findEssentialMat(a, b, K, getattr(cv2, method), 0.999, px)
        except cv2.error:  # USAC's assertion on some near-planar sets (:func:`ctnerf_lite.matchers.find_fundamental`)
            E, _ = cv2.findEssentialMat(a, b, K, cv2.RANSAC, 0.999, px)
        if E is None or E.shape != (3, 3):  # (several solutions come stacked [3k,3]: the first is the fit's)
            E = E[:3] if E is not None and E.shape[0] > 3 and E.shape[1] == 3 else None
        if E is None:
            continue
        d = _essential_sampson_px(E, a, b, K)
        if best is None or np.median(d) < best[0]:
            best = (float(np.median(d)), E, d)
    if best is None:
        return None
    _, E, d = best
    n, R, t, mask = cv2.recoverPose(E, a, b, K, mask=(d < ESSENTIAL_FITS[0][0]).astype(np.uint8)[:, None])
    m = mask.ravel() > 0
    if n < 8:
        return None
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([R, t])
    X = cv2.triangulatePoints(P1, P2, a[m].T, b[m].T)
    X = (X[:3] / X[3]).T  # [M,3]
    X = X[np.isfinite(X).all(1) & (X[:, 2] > 0)]
    if len(X) < 8:
        return None
    return w2c_to_c2w(R, t.ravel()), float(np.median(X[:, 2])), int(m.sum()), X


def two_view_parallax(q, p, K: np.ndarray, K2: np.ndarray | None = None):
    """How much parallax a pair of frames has: the median triangulation angle (deg) of its essential-matrix
    inliers (:func:`essential_init`), the angle at each point between the rays of the two cameras.  A pan on a
    tripod or two frames of a video a fraction of a degree apart sit near 0; the development suite's consecutive
    pairs at a median of 2.1 deg (synth_smallsteps) and more.
    -> (angle_deg, inliers) or None where the pair has no two-view solution."""
    r = essential_init(q, p, K, K2)
    if r is None:
        return None
    c2w, _, n, X = r  # X [M,3] in camera 1's frame, camera 2's centre at c2w[:3, 3]
    r1, r2 = X, X - c2w[:3, 3]
    cos = (r1 * r2).sum(1) / (np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1))
    return float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0))))), n


def pnp_init(X: np.ndarray, p: np.ndarray, K: np.ndarray, reproj_px: float = 2.0):
    """Camera pose from 3D points X [M,3] (world) seen at pixels p [M,2] (PnP-RANSAC + LM refinement).

    -> (c2w [4,4], n_inliers) or None.
    """
    import cv2

    if len(X) < 6:
        return None
    obj, img = np.ascontiguousarray(X, np.float64), np.ascontiguousarray(p, np.float64)  # p and K: +0.5 centres
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=300, reprojectionError=reproj_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return w2c_to_c2w(R, tvec.ravel()), len(inl)


def centre_given_rotation(X: np.ndarray, p: np.ndarray, K: np.ndarray, R: np.ndarray, reproj_px: float = 2.0,
                          iters: int = 200, seed: int = 0):
    """Camera centre C [3] from world points X [M,3] seen at pixels p [M,2] when the rotation R (c2w's) is known.

    The ray u = K^-1 p must be parallel to R^T (X - C): [u]x R^T C = [u]x R^T X, linear in C.  RANSAC over
    2-point samples, then least squares on the inliers.  -> (C [3], n_inliers) or None.
    """
    if len(X) < 6:
        return None
    u = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.linalg.inv(K).T  # [M,3]
    Y = X @ R  # R^T X, [M,3]
    ux = skew(torch.from_numpy(u)).numpy()  # [M,3,3]
    A, b = ux @ R.T, np.einsum("mij,mj->mi", ux, Y)  # [u]x R^T C = [u]x Y

    def solve(idx):
        return np.linalg.lstsq(A[idx].reshape(-1, 3), b[idx].reshape(-1), rcond=None)[0]

    def px_err(C):
        xc = (X - C) @ R
        z = xc[:, 2]
        uv = (xc @ K.T)[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None]
        return np.where(z > 0, np.linalg.norm(uv - p, axis=1), np.inf)

    rng = np.random.default_rng(seed)
    best = None
    for _ in range(iters):
        inl = px_err(solve(rng.choice(len(X), 2, replace=False))) < reproj_px
        if best is None or inl.sum() > best.sum():
            best = inl
    if best.sum() < 6:
        return None
    C = solve(np.flatnonzero(best))
    return C, int((px_err(C) < reproj_px).sum())


def translation_given_rotation(q: np.ndarray, p: np.ndarray, K: np.ndarray, K2: np.ndarray, R: np.ndarray,
                               px: float = 1.0, iters: int = 200, seed: int = 0):
    """Direction of camera 2's centre in camera 1's frame when their relative rotation R (c2w_2's, in camera 1)
    is known, from matches q [M,2] (image 1) <-> p [M,2] (image 2).

    The rays x1 = K^-1 q and R x2 (x2 = K2^-1 p) and the baseline t are coplanar: t . (x1 x R x2) = 0, linear
    in t.  RANSAC over 2-point samples (t = a_i x a_j), then the inliers' null vector (SVD); inliers are matches
    within ``px`` Sampson pixels.  What a rotation is worth to these matches: the count answers it without
    depth.  -> (t [3] unit, n_inliers) or None.
    """
    if len(q) < 6:
        return None
    x1 = np.concatenate([q, np.ones((len(q), 1))], 1) @ np.linalg.inv(K).T  # [M,3]
    x2 = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.linalg.inv(K2).T  # [M,3]
    A = np.cross(x1, x2 @ R.T)  # [M,3], rows a_m with a_m . t = 0
    A /= np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-12)
    qt, pt = torch.from_numpy(np.asarray(q, np.float64)), torch.from_numpy(np.asarray(p, np.float64))
    Kt, K2t, eye = torch.from_numpy(np.asarray(K, np.float64)), torch.from_numpy(np.asarray(K2, np.float64)), \
        torch.eye(4, dtype=torch.float64)

    def err(t):  # Sampson px of every match for the poses I and [R | t]
        c2w = eye.clone()
        c2w[:3, :3], c2w[:3, 3] = torch.from_numpy(R), torch.from_numpy(t)
        return sampson_px(qt, pt, eye, c2w, Kt, K2t).numpy()

    rng = np.random.default_rng(seed)
    hyp = []  # the 2-point samples' directions [H,3], drawn as one loop would draw them
    for _ in range(iters):
        i, j = rng.choice(len(q), 2, replace=False)
        t = np.cross(A[i], A[j])
        if np.linalg.norm(t) >= 1e-9:
            hyp.append(t / np.linalg.norm(t))
    if not hyp:
        return None
    inl = _sampson_px_models(qt, pt, R, np.stack(hyp), Kt, K2t) < px  # [H,M]: every sample's inliers at once
    best = inl[int(np.argmax(inl.sum(1)))]  # the first sample with the most, as a loop keeping the best finds it
    if best.sum() < 2:
        return None
    t = np.linalg.svd(A[best])[2][-1]
    return t, int((err(t) < px).sum())


def _sampson_px_models(q: torch.Tensor, p: torch.Tensor, R: np.ndarray, ts: np.ndarray, K: torch.Tensor,
                       K2: torch.Tensor) -> np.ndarray:
    """:func:`sampson_px` of the same matches (q, p [M,2], float64) for many poses of camera 2 at once: camera 1
    at the identity, camera 2 at [R | t] for each row of ts [H,3] (kornia's F, the points shared by every model).
    -> [H, M] pixels."""
    from kornia.geometry.epipolar import essential_from_Rt, fundamental_from_essential, sampson_epipolar_distance

    H = len(ts)
    c2w = torch.eye(4, dtype=torch.float64).repeat(H, 1, 1)
    c2w[:, :3, :3], c2w[:, :3, 3] = torch.from_numpy(np.asarray(R, np.float64)), torch.from_numpy(ts)
    w2 = torch.linalg.inv(c2w)  # world-to-camera of camera 2; camera 1's is the identity
    eye3, zero = torch.eye(3, dtype=torch.float64).expand(H, 3, 3), torch.zeros(H, 3, 1, dtype=torch.float64)
    F = fundamental_from_essential(essential_from_Rt(eye3, zero, w2[:, :3, :3], w2[:, :3, 3:]),
                                   K.expand(H, 3, 3), K2.expand(H, 3, 3))  # [H,3,3]
    d2 = sampson_epipolar_distance(q[None], p[None], F, squared=True)  # [H, M]
    return torch.sqrt(d2 + 1e-8).numpy()


def init_loop(rels: dict, pairs: dict, Ks: dict, px: float = 1.0):
    """Beyond the paper: do the first three frames' two-view solutions agree around their loop, and if not, which
    one do the other two explain best?

    rels: {(a, b): c2w of b in a's frame [4,4]} for the edges (0,1), (1,2), (0,2) of frames 0 < 1 < 2 (keys are
    frame ids); pairs: {(a, b): (q, p)} their matches (numpy [M,2]); Ks: frame -> K [3,3].  For each edge, its
    matches' inliers under its own rotation against under the rotation the other two edges predict (each with
    its best translation, :func:`translation_given_rotation`): the edge that loses the smallest share is the
    one the loop leaves out.  -> {"loop_deg", "loss" {edge: share}, "drop" edge}.
    """
    (a, b), (_, c) = sorted(rels)[:2]  # (0,1) and (0,2)
    R = {k: np.asarray(v[:3, :3], np.float64) for k, v in rels.items()}
    pred = {(a, b): R[(a, c)] @ R[(b, c)].T, (b, c): R[(a, b)].T @ R[(a, c)], (a, c): R[(a, b)] @ R[(b, c)]}
    loss = {}
    for e in ((a, b), (b, c), (a, c)):
        q, p = pairs[e]
        own = translation_given_rotation(q, p, Ks[e[0]], Ks[e[1]], R[e], px)
        other = translation_given_rotation(q, p, Ks[e[0]], Ks[e[1]], pred[e], px)
        n_own, n_other = (own[1] if own else 0), (other[1] if other else 0)
        loss[e] = (n_own - n_other) / max(n_own, 1)
    return {"loop_deg": float(rotation_error_deg(pred[(a, c)], R[(a, c)])), "loss": loss,
            "drop": min(loss, key=loss.get)}


def object_bounds(X: np.ndarray, max_radius: float, ratio: float = 2.0):
    """Beyond the paper: a tight field box for a compact object seen from outside, from triangulated points.

    X [M,3] in the first camera's frame, scaled so that the median depth is 1.  When the depth range is narrow
    (98th / 2nd percentile < ``ratio``: an object, not a room), the box is centred on the points' robust bounding
    box with 3x its largest half-size (room for the sides not yet seen), and near / far bracket it.
    -> (center [3], radius, near, far) or None (keep the configured bounds).
    """
    lo, hi = np.percentile(X, 2, axis=0), np.percentile(X, 98, axis=0)
    if lo[2] <= 0 or hi[2] / lo[2] >= ratio:
        return None
    c = (lo + hi) / 2
    r = float(min(max_radius, 3.0 * (hi - lo).max() / 2))
    dist = float(np.linalg.norm(c))
    return c, r, max(0.05, dist - 1.5 * r), dist + 2 * r


def frame_quality(c2w, Ks, pairs: dict, edges: list, frames: list, max_sampson_px: float = 2.0,
                  min_matches: int = 20) -> list:
    """Per-frame registration record from the final poses and the verified matches (depth-free, so it does not
    trust the field).

    c2w [N,4,4] and Ks [N,3,3] tensors, pairs {(i, j): (q, p, conf)}, edges [(i, j)] used for frame i,
    frames: the frame indices to judge.  A frame is *registered* when it has at least ``min_matches`` verified
    matches to other posed frames and the median Sampson distance of those matches to the estimated epipolar
    geometry is below ``max_sampson_px``; otherwise the record says why.  -> [{"frame", "matches", "edges",
    "sampson_px_median", "sampson_px_p90", "registered", "reason"}].
    """
    out, of, px = [], {}, {}  # of: frame -> its edges in order; px: an edge's distances, for both its frames
    for a, b in edges:
        for k in {a, b}:
            of.setdefault(k, []).append((a, b))
    for i in frames:
        ds, n, nb, per = [], 0, [], {}
        for a, b in of.get(i, []):
            key = (min(a, b), max(a, b))
            if key not in pairs or len(pairs[key][0]) == 0:
                continue
            q, p, _ = pairs[key]
            n += len(q)
            nb.append(b if a == i else a)
            if key not in px:
                with torch.no_grad():
                    px[key] = sampson_px(q, p, c2w[key[0]], c2w[key[1]], Ks[key[0]], Ks[key[1]])
            ds.append(px[key])
            per[nb[-1]] = round(float(ds[-1].median()), 3)
        rec = {"frame": int(i), "matches": int(n), "edges": sorted(set(int(k) for k in nb))}
        rec["edge_matches"] = [len(pairs[(min(i, e), max(i, e))][0]) for e in rec["edges"]]  # per edge
        rec["edge_sampson_px"] = [per[e] for e in rec["edges"]]  # per edge: its own matches' median
        if ds:
            d = torch.cat(ds)
            rec["sampson_px_median"] = round(float(d.median()), 3)
            rec["sampson_px_p90"] = round(float(d.quantile(0.9)), 3)
        if n < min_matches:
            rec.update(registered=False, reason=f"only {n} verified matches to other frames (< {min_matches})")
        elif not torch.isfinite(c2w[i]).all():
            rec.update(registered=False, reason="no finite pose")
        elif rec["sampson_px_median"] > max_sampson_px:
            rec.update(registered=False, reason=f"pose inconsistent with its matches: median epipolar error "
                                                f"{rec['sampson_px_median']:.2f} px (> {max_sampson_px})")
        else:
            rec.update(registered=True, reason="")
        out.append(rec)
    return out


def _union_find(nodes, links):
    """Connected components of the graph (``nodes``, ``links`` [(a, b)]): -> find(k), the root of k's component."""
    root = {k: k for k in nodes}

    def find(k):
        while root[k] != k:
            root[k] = root[root[k]]
            k = root[k]
        return k

    for a, b in links:
        root[find(a)] = find(b)
    return find


def bridges(nodes, links) -> set:
    """The links whose removal disconnects their two ends (Tarjan's low-link numbers, iterative; a link repeated,
    either way round, is no bridge).  nodes, links [(a, b)] -> {(a, b)}."""
    adj = {k: [] for k in nodes}
    for n, (a, b) in enumerate(links):
        adj.setdefault(a, []).append((b, n))
        adj.setdefault(b, []).append((a, n))
    disc, low, out = {}, {}, set()
    for s in adj:
        if s in disc:
            continue
        disc[s] = low[s] = len(disc)
        stack = [(s, -1, iter(adj[s]))]  # (node, the link it was reached by, its links still to look at)
        while stack:
            v, via, todo = stack[-1]
            for w, n in todo:
                if n == via:
                    continue
                if w in disc:
                    low[v] = min(low[v], disc[w])
                else:
                    disc[w] = low[w] = len(disc)
                    stack.append((w, n, iter(adj[w])))
                    break
            else:
                stack.pop()
                if stack:
                    u = stack[-1][0]
                    low[u] = min(low[u], low[v])
                    if low[v] > disc[u]:
                        out.add(via)
    return {tuple(links[n]) for n in out}


def contested_links(frames, joins, off: dict) -> dict:
    """The links that alone join two parts of a reconstruction while another link between the same two parts
    disagrees with the poses: the bridges of the graph of agreeing links ``joins`` {(a, b): ...} over ``frames``,
    each with the disagreeing links ``off`` {(a, b): px} that cross it.  -> {bridge: [crossing links]}.

    Two parts that only one match set places against each other are placed by that set alone; where a second set
    between them disagrees, nothing confirms the first.  Measured on synth_repetitive at seed 604: frames 7-20 and
    21-29 passed at 12.0 deg (exit 0), 24 deg apart through link 20-21, whose 79 matches on the tiles fit the run's
    poses at 0.27 px and the true ones at 0.28 px (a plane's two-view ambiguity), while link 20-22 sat at 2.51 px.
    On the 58 other runs kept from the suite and its held-out seeds, the worst link crossing a lone one sits at
    1.06 px (lego_orbit: 11-13, 20 matches, against 12-13), hence cfg.link_contest_px 2."""
    if not off:  # nothing disagrees: nothing to contest
        return {}
    whole, lone = _union_find(frames, joins), bridges(frames, list(joins))
    out = {}
    for e in joins:
        if e not in lone:
            continue  # another path joins its ends: not a bridge
        find = _union_find(frames, [x for x in joins if x != e])
        crossing = [x for x in off if whole(x[0]) == whole(e[0]) == whole(x[1]) and
                    {find(x[0]), find(x[1])} == {find(e[0]), find(e[1])}]
        if crossing:
            out[e] = sorted(crossing)
    return out


def connected_check(recs: list, weak_below: int = 0, near: int = 3, link_max_px: float = 0.0,
                    contest_px: float = 0.0) -> list:
    """One reconstruction, not several: the registered frames are split into connected components by the edges
    between them (each record's ``edges``: the match sets that placed it).  The largest component stays (the
    earliest on a tie); a frame of any other fails, since its placement relative to the main one came only
    through frames that failed their checks, which no check of its own can see (measured on synth_repetitive:
    frames 3-15 and 20-26 registered, joined only through the failed 16-19, and 2.4 deg apart).
    An edge between frames more than ``near`` apart in the sequence with fewer than ``weak_below`` verified
    matches (the record's ``edge_matches``) does not join parts: on repetitive texture such far links are false
    match sets that the poses were bent to agree with (measured on synth_repetitive at seed 204: frames 9-21 and
    24-29 + 0, each consistent within 0.4 deg, tied only by links 0-10, 16-27, 20-29 of 21-30 matches, 108-132
    deg of the orbit apart, so the two parts sat 27 deg apart and all 20 frames passed at 14.8 deg).
    With ``link_max_px`` > 0 an edge whose own matches' median epipolar error (the record's ``edge_sampson_px``)
    is above it does not join parts either: a frame's check pools its edges, so one link that disagrees with the
    poses hides among its good ones (measured on synth_repetitive at seed 504: frames 0-9 and 10-18, each within
    1.1 deg of the truth aligned on itself, 9.3 deg apart through link 9-10, whose 79 matches sit at 0.61 px under
    the run's poses and 0.17 px under the true ones; frames 9 and 10 passed at 0.37 px).  And then a link that
    alone joins two parts does not join them when another link between the same two parts disagrees with the poses
    by more than ``contest_px`` > 0 (:func:`contested_links`).
    recs: :func:`frame_quality` records (updated and returned)."""
    ok = {r["frame"] for r in recs if r["registered"]}
    weak: dict = {}  # (a, b) -> matches of the far, weak links left out
    off: dict = {}  # (a, b) -> median px of the links whose own matches disagree with the poses
    joins: dict = {}  # (a, b) -> matches (or None) of the links that join parts
    for r in recs:
        counts = r.get("edge_matches") or [None] * len(r.get("edges", []))
        errs = r.get("edge_sampson_px") or [None] * len(r.get("edges", []))
        for k, m, px in zip(r.get("edges", []), counts, errs):
            if r["frame"] in ok and k in ok:
                key = (min(k, r["frame"]), max(k, r["frame"]))
                if m is not None and abs(k - r["frame"]) > near and m < weak_below:
                    weak[key] = m
                    continue
                if px is not None and link_max_px > 0 and px > link_max_px:
                    off[key] = px
                    continue
                joins[key] = m
    contested = contested_links(ok, joins, {k: v for k, v in off.items() if v > contest_px}) if contest_px > 0 else {}
    find = _union_find(ok, [e for e in joins if e not in contested])
    comps: dict = {}
    for k in sorted(ok):
        comps.setdefault(find(k), []).append(k)
    if len(comps) < 2:
        return recs
    main = max(comps.values(), key=lambda c: (len(c), -c[0]))
    for r in recs:
        if r["registered"] and r["frame"] not in main:
            part = comps[find(r["frame"])]
            def across(d):
                return [(a, b, v) for (a, b), v in sorted(d.items()) if (a in part and b in main) or
                        (b in part and a in main)]

            links = [f"{a}-{b} ({m})" for a, b, m in across(weak)]
            why = (f" or by far links with few matches (< {weak_below}: {', '.join(links)}), which repetitive "
                   f"texture makes false") if links else ""
            bent = [f"{a}-{b} ({px:.2f} px)" for a, b, px in across(off)]
            why += (f" or by links whose own matches disagree with the poses (median epipolar error > "
                    f"{link_max_px} px: {', '.join(bent)}): the two parts are bent against each other "
                    f"there") if bent else ""
            lone = [f"{a}-{b}" + (f" ({joins[(a, b)]})" if joins[(a, b)] is not None else "") + " against "
                    + ", ".join(f"{c}-{d} ({off[(c, d)]:.2f} px)" for c, d in contested[(a, b)])
                    for a, b in sorted(contested) if (a in part and b in main) or (b in part and a in main)]
            why += (f" or by a lone link that the other links between the two parts contradict ({'; '.join(lone)}): "
                    f"on planar or repetitive texture one match set can fit a wrong relative pose as well as the "
                    f"true one") if lone else ""
            r.update(registered=False, part=list(part),
                     reason=f"not connected to the main reconstruction (frames {_span(main)}) by matches between "
                            f"registered frames: its part (frames {_span(part)}) was placed only through frames that "
                            f"failed their checks{why}")
    return recs


def field_warning(log: list, max_ratio: float = 4.0) -> dict | None:
    """Whether the field still fits the images at the end: its photometric loss in the last ``refit`` (else
    ``post``) stage against the first ``global`` stage's, both from the log.  A field trained on poses that were
    far off (the final BA then moving them by many degrees) or that diverged ends several times worse, though the
    poses may be right; its renders and rendered depth are then not to be trusted.  -> a warning {"frame": None,
    "kind": "field-fit", "message"} when the ratio exceeds ``max_ratio`` (> 0), else None."""
    first = next((e["photo"] for e in log if e.get("stage") == "global" and np.isfinite(e.get("photo", np.nan))),
                 None)
    last = next((e["photo"] for e in reversed(log) if e.get("stage") in ("refit", "post")
                 and np.isfinite(e.get("photo", np.nan))), None)
    if max_ratio <= 0 or first is None or last is None or first <= 0 or last <= max_ratio * first:
        return None
    return {"frame": None, "kind": "field-fit",
            "message": f"the field does not fit the images: its photometric loss ends at {last:.4f}, "
                       f"{last / first:.1f}x its {first:.4f} after the first global BA (> {max_ratio:g}x); its renders "
                       f"and rendered depth are not to be trusted (the poses rest on the tracks' bundle adjustment)"}


def chain_warnings(c2w, Ks, pairs: dict, frames: list, min_matches: int = 25, min_parallax_px: float = 0.5,
                   jump_ratio: float = 5.0, names: list | None = None, centre_sd: dict | None = None,
                   max_centre_sd: float = 0.01) -> list:
    """Warnings a user needs about the chain of posed ``frames`` (sorted indices), from the final poses and the
    verified matches of each consecutive pair (depth-free):

    - ``low-matches``: fewer than ``min_matches`` verified matches between consecutive frames;
    - ``no-parallax``: the median residual of the matches under the rotation-only (infinite) homography
      K_b R_b^T R_a K_a^-1 is below ``min_parallax_px``: the two views are (almost) the same or differ by a pure
      rotation, so the frame's position (and the scene's depth) is not constrained by them.  With ``centre_sd``
      ({frame: share}, :func:`centre_sd` from the final BA) a frame whose step's centre the tracks' points fix to
      within ``max_centre_sd`` of the scene's depth is not warned of: its position rests on points triangulated
      from other frames (a pause or a pan inside a sequence that moves elsewhere);
    - ``pose-jump``: a step between consecutive frames ``jump_ratio`` times the median step (centre distance, or
      rotation angle when it is also above 15 degrees).
    c2w [N,4,4], Ks [N,3,3] (tensors or arrays), pairs {(i, j): (q, p, conf)}, ``names`` label the frames in the
    messages (default "frame <index>").  -> [{"frame", "kind", "message"}].
    """
    c2w, Ks = _np64(torch.as_tensor(c2w)), _np64(torch.as_tensor(Ks))

    def nm(k):
        return names[k] if names is not None else f"frame {k}"

    out = []
    steps = [(a, b) for a, b in zip(frames[:-1], frames[1:])]
    for a, b in steps:
        key = (min(a, b), max(a, b))
        if key not in pairs:
            continue
        q, p, _ = (x.double().numpy() if torch.is_tensor(x) else np.asarray(x, np.float64) for x in pairs[key])
        if len(q) < min_matches:
            out.append({"frame": int(b), "kind": "low-matches",
                        "message": f"{nm(b)}: only {len(q)} verified matches with {nm(a)} (< {min_matches}); "
                                   f"its pose rests on little evidence"})
        if len(q):
            H = Ks[b] @ c2w[b, :3, :3].T @ c2w[a, :3, :3] @ np.linalg.inv(Ks[a])
            x = np.concatenate([q, np.ones((len(q), 1))], 1) @ H.T
            r = float(np.median(np.linalg.norm(x[:, :2] / x[:, 2:3] - p, axis=1)))
            fixed = centre_sd is not None and centre_sd.get(b) is not None and centre_sd[b] <= max_centre_sd
            if r < min_parallax_px and not fixed:
                out.append({"frame": int(b), "kind": "no-parallax",
                            "message": f"{nm(b)}: near-zero parallax with {nm(a)} (median {r:.2f} px after "
                                       f"removing the rotation): the same view or a pure rotation, so its position "
                                       f"is not constrained"})
    if len(steps) >= 3:
        C = c2w[:, :3, 3]
        dist = np.array([np.linalg.norm(C[b] - C[a]) for a, b in steps])
        ang = np.array([rotation_error_deg(c2w[a, :3, :3], c2w[b, :3, :3]) for a, b in steps])
        md, ma = np.median(dist), np.median(ang)
        for (a, b), d, g in zip(steps, dist, ang):
            if np.isfinite(d) and d > jump_ratio * md and md > 0:
                out.append({"frame": int(b), "kind": "pose-jump",
                            "message": f"{nm(b)}: its centre moved {d / md:.1f}x the median step from {nm(a)}; "
                                       f"check it (a wrong pose, or a cut in the sequence)"})
            elif np.isfinite(g) and g > max(15.0, jump_ratio * ma):
                out.append({"frame": int(b), "kind": "pose-jump",
                            "message": f"{nm(b)}: it turned {g:.0f} deg from {nm(a)} ({g / max(ma, 1e-9):.1f}x "
                                       f"the median step); check it"})
    return out


def link_max_px(cfg) -> float:
    """The median epipolar error (px) beyond which a link's own matches join no parts in the final verdict
    (:func:`connected_check`): the registration check's own cfg.quality_max_sampson_px with cfg.link_check, else
    0 (off)."""
    return cfg.quality_max_sampson_px if cfg.link_check else 0.0


def link_contest_px(cfg) -> float:
    """The median epipolar error (px) beyond which a link contests a lone link between the same two parts in the
    final verdict (:func:`contested_links`): cfg.link_contest_px with cfg.link_check, else 0 (off)."""
    return cfg.link_contest_px if cfg.link_check else 0.0


def judge_registration(c2w, Ks, sparse: dict, edges: list, frames: list, cfg, rejected=(), final: bool = True,
                       twoview_cache: dict | None = None) -> list:
    """The registration verdict of ``frames``: :func:`frame_quality` on the sparse matches of ``edges``
    (cfg.quality_min_matches, cfg.quality_max_sampson_px), then :func:`connected_check` (far links with fewer than
    cfg.link_min_matches matches, and with cfg.link_check links whose own matches are beyond
    cfg.quality_max_sampson_px, join no parts in the ``final`` verdict only), then :func:`multiview_check` over
    the sparse pairs that were not ``rejected`` (cfg.mv_*), and in the ``final`` verdict :func:`scale_check`,
    :func:`twoview_check` (cfg.twoview_*; ``twoview_cache`` keeps its per-pair fits between calls) and
    :func:`parallax_check` (cfg.verify_turn_deg), then the parts again.  -> the records."""
    recs = frame_quality(c2w, Ks, sparse, edges, frames, cfg.quality_max_sampson_px, cfg.quality_min_matches)
    recs = connected_check(recs, cfg.link_min_matches if final else 0, link_max_px=link_max_px(cfg) if final else 0.0,
                           contest_px=link_contest_px(cfg) if final else 0.0)
    kept = {k: v for k, v in sparse.items() if k not in set(rejected)}
    recs = multiview_check(recs, c2w, Ks, kept, cfg)
    if not final:
        return recs
    recs = scale_check(recs, c2w, Ks, kept, edges, cfg.scale_min_tracks, cfg.track_max_px, cfg.scale_max_ratio)
    n_ok = sum(r["registered"] for r in recs)
    cache = {} if twoview_cache is None else twoview_cache
    recs = twoview_check(recs, Ks, sparse, cfg.twoview_max_ratio, cfg.twoview_min_px, cfg.twoview_run_share, cache)
    recs = parallax_check(recs, c2w, Ks, kept, cfg.verify_turn_deg, cfg.twoview_max_ratio, cfg.twoview_min_px,
                          cfg.twoview_run_share, cache)
    if sum(r["registered"] for r in recs) == n_ok:
        return recs
    return connected_check(recs, cfg.link_min_matches, link_max_px=link_max_px(cfg), contest_px=link_contest_px(cfg))


def other_parts(c2w, Ks, sparse: dict, edges: list, recs: list, cfg, rejected=(),
                twoview_cache: dict | None = None) -> list:
    """Beyond the main reconstruction, as incremental SfM writes several models: the parts the final verdict split
    off whole (``part`` in their records: :func:`connected_check`, joined to the main part only through frames that
    failed; :func:`scale_check`, not tied to its scale), each judged again as a reconstruction of its own by the
    same checks (:func:`judge_registration` on its frames and the ``edges`` between them; what that splits off is
    judged the same way).  A part's poses are the run's: consistent within it, but in axes and a scale of their
    own, not the main part's (:meth:`Optimiser.solve_parts` solves each again on its own).
    -> [sorted frame lists of at least cfg.part_min_frames frames], largest first (the earlier on a tie); [] with
    cfg.part_min_frames 0."""
    need, out = cfg.part_min_frames, []
    if need <= 0:
        return out
    failed = {r["frame"] for r in recs if not r["registered"]}

    def judge(frames: list, depth: int):
        fs = set(frames)
        sub = judge_registration(c2w, Ks, sparse, [e for e in edges if e[0] in fs and e[1] in fs], frames, cfg,
                                 rejected, True, twoview_cache)
        ok = sorted(r["frame"] for r in sub if r["registered"])
        if len(ok) >= need:
            out.append(ok)
        for g in sorted({tuple(r["part"]) for r in sub if not r["registered"] and r.get("part")}):
            if len(g) >= need and depth < 3:  # a part of the part
                judge(list(g), depth + 1)

    for g in sorted({tuple(sorted(r["part"])) for r in recs if not r["registered"] and r.get("part")}):
        g = [k for k in g if k in failed]
        if len(g) >= need:
            judge(g, 0)
    return sorted(out, key=lambda p: (-len(p), p[0]))


def twoview_residual_px(q: torch.Tensor, p: torch.Tensor, K1: torch.Tensor, K2: torch.Tensor) -> float | None:
    """The median Sampson distance (px) of matches q <-> p [M,2] to their own best two-view geometry: the essential
    matrix fitted to them alone (:func:`essential_init`), the floor that any pair of poses can reach on them.
    -> px, or None where the pair has no two-view solution."""
    r = essential_init(q.numpy(), p.numpy(), K1.numpy(), K2.numpy())
    if r is None:
        return None
    rel = torch.as_tensor(r[0], dtype=torch.float32)
    with torch.no_grad():
        return float(sampson_px(q.float(), p.float(), torch.eye(4), rel, K1.float(), K2.float()).median())


def twoview_floor(key: tuple, pairs: dict, Ks, cache: dict) -> float | None:
    """:func:`twoview_residual_px` of the matches of edge ``key`` = (i, j), i < j, kept in ``cache``; None for a set
    of fewer than 8 matches or without a two-view solution."""
    if key not in cache:
        q, p, _ = pairs[key]
        cache[key] = twoview_residual_px(q, p, Ks[key[0]], Ks[key[1]]) if len(q) >= 8 else None
    return cache[key]


def twoview_floors(keys, pairs: dict, Ks, cache: dict) -> None:
    """:func:`twoview_floor` of every edge in ``keys`` not yet in ``cache``, fitted on torch's threads at once
    (OpenCV's fits release the interpreter; a 300-frame walk's final verdict fits ~10,000 edges, 6 fits each)."""
    from concurrent.futures import ThreadPoolExecutor

    todo = sorted({k for k in keys if k not in cache})
    workers = max(1, min(torch.get_num_threads(), len(todo)))
    if workers == 1:
        for k in todo:
            twoview_floor(k, pairs, Ks, cache)
        return
    with ThreadPoolExecutor(workers) as ex:
        found = list(ex.map(lambda k: twoview_floor(k, pairs, Ks, {}), todo))
    cache.update(zip(todo, found))


def twoview_check(recs: list, Ks, pairs: dict, ratio: float, min_px: float, run_share: float = 0.25,
                  cache: dict | None = None) -> list:
    """Do the poses explain each match set as well as its own two-view geometry does?  An edge *disagrees* when the
    median Sampson error of its matches under the final poses (the record's ``edge_sampson_px``) is above ``ratio``
    times, and ``min_px`` above, the same matches' error under the essential matrix fitted to them alone
    (:func:`twoview_residual_px`).  Poses in the right basin sit near that floor on every edge (their errors are
    the matches' noise); poses in a wrong one can fit every near pair and still miss the far ones, their error
    growing with the baseline.  Where ``run_share`` of the registered frames' edges disagree the reconstruction is
    wrong as a whole and no frame counts as registered; otherwise a frame fails alone when half of its edges do.

    Measured on the first 40 frames of a forward walk that starts slowly towards a wall (synth_walk_start): 40 of 40
    passed every other check at 174 deg; frame 0's matches with frame 39 sit at 0.58 px under the poses, 0.05 px
    under their own essential matrix and 0.05 px under the true poses.  ``ratio`` 0: off.  ``cache``: {(i, j):
    floor px} kept between calls.  recs: :func:`frame_quality` records (updated and returned)."""
    if ratio <= 0:
        return recs
    cache = {} if cache is None else cache
    Ks = torch.as_tensor(np.asarray(Ks))
    ok = {r["frame"] for r in recs if r["registered"]}
    twoview_floors([(min(r["frame"], e), max(r["frame"], e)) for r in recs if r["registered"] for e in r["edges"]],
                   pairs, Ks, cache)
    bad, seen = {}, {}  # (i, j) -> (pose px, floor px) of the disagreeing edges; every judged edge
    for r in recs:
        if not r["registered"]:
            continue
        floors = []
        for e, px in zip(r["edges"], r["edge_sampson_px"]):
            key = (min(r["frame"], e), max(r["frame"], e))
            f = twoview_floor(key, pairs, Ks, cache)
            floors.append(None if f is None else round(f, 3))
            if f is None or e not in ok:
                continue
            seen[key] = (px, f)
            if px > ratio * f and px - f > min_px:
                bad[key] = (px, f)
        r["edge_twoview_px"] = floors  # per edge: its matches' error under their own essential matrix
    if not bad:
        return recs

    def worst(keys):
        k = max(keys, key=lambda k: bad[k][0] - bad[k][1])
        return f"{k[0]}-{k[1]}: {bad[k][0]:.2f} px against {bad[k][1]:.2f} px"

    whole = len(bad) >= run_share * len(seen)
    for r in recs:
        if not r["registered"]:
            continue
        mine = [k for k in bad if r["frame"] in k]  # (bad holds only edges between registered frames)
        n = sum(1 for k in seen if r["frame"] in k)
        if whole:
            r.update(registered=False, reason=(
                f"the reconstruction is inconsistent: its poses explain {len(bad)} of its {len(seen)} match sets "
                f"more than {ratio:g}x worse than the sets' own two-view geometry does (worst {worst(bad)}), a "
                f"wrong solution that nearby frames agree on (a slow start, a plane ahead) "
                f"(--set twoview_max_ratio=0 keeps it)"))
        elif mine and 2 * len(mine) >= n:
            r.update(registered=False, reason=(
                f"pose inconsistent with {len(mine)} of its {n} match sets: more than {ratio:g}x their own "
                f"two-view geometry's error (worst {worst(mine)})"))
    return recs


def turned_step(c2w_a: torch.Tensor, c2w_b: torch.Tensor, deg: float, axis: int) -> torch.Tensor:
    """c2w_b with its centre moved so that the direction of travel from a to b, seen in camera a, turns by ``deg``
    about one of four axes perpendicular to it (``axis`` 0-3: 0, 45, 90, 135 deg around it); the distance and
    both orientations stay.  c2w [4,4] -> [4,4]."""
    rel = torch.linalg.inv(c2w_a) @ c2w_b
    t = rel[:3, 3]
    n = t / t.norm().clamp_min(1e-12)
    other = torch.zeros_like(n)
    other[int(n.abs().argmin())] = 1.0  # the axis least parallel to n
    u1 = torch.linalg.cross(n, other)
    u1 = u1 / u1.norm()
    u2 = torch.linalg.cross(n, u1)
    phi = math.pi * axis / 4
    u = math.cos(phi) * u1 + math.sin(phi) * u2
    rel = rel.clone()
    rel[:3, 3] = so3_exp(u * math.radians(deg)) @ t
    return c2w_a @ rel


def _median_or_none(v: list) -> str:
    v = [x for x in v if x is not None]
    return f"{float(np.median(v)):.2f}" if v else "none with a two-view solution"


def parallax_check(recs: list, c2w, Ks, pairs: dict, turn_deg: float, ratio: float, min_px: float,
                   run_share: float = 0.25, cache: dict | None = None) -> list:
    """Can the reconstruction be verified at all?  The checks see a wrong translation only through parallax, and
    only where it moves the matches by more than their noise.  So test them: turn the direction of travel of every
    edge between registered frames by ``turn_deg`` (each about the one of four perpendicular axes that moves its
    matches least) and judge the turned poses as :func:`twoview_check` would (an edge disagrees above ``ratio``
    times, and ``min_px`` over, its matches' error under their own essential matrix).  Where fewer than
    ``run_share`` of the edges would disagree, a wrong translation of that size would pass, and no frame counts as
    registered.  Where (almost) nothing has parallax (fewer than MV_MIN_OBS tracks at 1 deg or more: identical
    frames, a pan on a tripod), the positions are left to :func:`chain_warnings`' no-parallax warning instead.

    It replaces a rule on the tracks' median triangulation angle (2 deg), which refused the first 40 frames of a
    slow forward walk (synth_walk_start: 1.5 deg, poses 0.21 deg off, SIFT at 0.05 px) as readily as a blurred
    video.  Measured on the runs kept from the suite (E6, 590fb31) and its real held-out cases: a turn of 2 deg is
    seen by >= 25 % of the edges on all but synth_video and synth_walk_start (10 % and 15 %), of 10 deg by 64 %
    (synth_walk_start), 72 % (synth_video) and 83-100 % of them on every other case (the real ones >= 94 %).
    ``turn_deg`` 0: off;
    ``cache`` as :func:`twoview_check`'s.  recs: :func:`frame_quality` records (updated and returned)."""
    ok = sorted(r["frame"] for r in recs if r["registered"])
    if turn_deg <= 0 or ratio <= 0 or len(ok) < 3:
        return recs
    cache = {} if cache is None else cache
    edges = sorted(k for k in pairs if k[0] in ok and k[1] in ok)
    T = build_tracks(pairs, edges)
    if T.n == 0:
        return recs
    c2w = torch.nan_to_num(c2w.detach().double())
    Ks = torch.as_tensor(np.asarray(Ks)).double()
    _, valid, angle = triangulate_tracks(T, c2w, Ks, ok, min_angle_deg=0.0, return_angle=True)
    if int((angle[valid] >= 1.0).sum()) < MV_MIN_OBS:
        return recs
    judged = [e for e in edges if len(pairs[e][0]) >= 8]
    seen, floors = 0, []
    for a, b in judged:
        if seen >= run_share * len(judged):  # enough edges see the turn already: verified
            return recs
        f = twoview_floor((a, b), pairs, Ks.float(), cache)
        floors.append(f)
        if f is None:  # no two-view solution (no baseline to speak of): any direction of travel passes it
            continue
        q, p, _ = pairs[(a, b)]
        q, p = q.double(), p.double()
        with torch.no_grad():
            px = min(float(sampson_px(q, p, c2w[a], turned_step(c2w[a], c2w[b], turn_deg, ax), Ks[a], Ks[b]).median())
                     for ax in range(4))
        seen += px > ratio * f and px - f > min_px
    if not judged or seen >= run_share * len(judged):
        return recs
    why = (f"the reconstruction cannot be verified: with every step's direction of travel turned by {turn_deg:g} "
           f"deg its poses would still explain {len(floors) - seen} of its {len(floors)} match sets within "
           f"{ratio:g}x their own two-view geometry (only {100 * seen / len(floors):.0f} % would disagree, < "
           f"{100 * run_share:.0f} %): its parallax is too small against its matches' noise (median "
           f"{_median_or_none(floors)} px) for any check to see a wrong translation (the camera moves too "
           f"little: with keyframes at a wider keyframe_min_deg, or --stride, its steps widen)")
    for r in recs:
        if r["registered"]:
            r.update(registered=False, reason=why)
    return recs


REREGISTERED = "re-registered at the end"  # what :meth:`Optimiser.reregister` writes into a frame's init_info


def false_matches_abound(n_rejected: int, n_edges: int, share: float) -> bool:
    """Do false match sets abound?  At least ``share`` (> 0) of the verified match sets (``n_rejected`` dropped as
    disagreeing with the poses, :meth:`Optimiser.prune_edges`, and ``n_edges`` kept) were dropped."""
    return share > 0 and n_rejected > 0 and n_rejected >= share * (n_rejected + n_edges)


def false_match_check(recs: list, n_edges: int, rejected, share: float, placed_late=(), weak_below: int = 0,
                      link_max_px: float = 0.0, contest_px: float = 0.0) -> list:
    """Re-registration's placements, where false match sets abound: when ``rejected`` (the verified match sets that
    :meth:`Optimiser.prune_edges` dropped as disagreeing with the poses) is at least ``share`` of them and the
    ``n_edges`` kept, and any frame of ``recs`` failed, the frames of ``placed_late`` (placed at the end by
    :meth:`Optimiser.reregister`) do not count as registered, and the rest is judged again as one connected part
    (:func:`connected_check`, ``weak_below``, ``link_max_px``).  ``share`` 0: never.

    RANSAC verifies a match set by one relative pose; on repetitive texture or a symmetric scene a false set passes
    that as easily as a true one, and where several agree no check of matches can tell them from the truth.
    Measured on the suite and its held-out seeds: 0.53-0.59 of the verified sets dropped on every synth_repetitive
    run, at most 0.08 on every other case.  Re-registration places a frame by PnP on tracks, which such sets can
    carry: synth_repetitive at seed 304 passed 18 frames at 4.7 deg, frames 0-3 placed at the end 9 deg off (PnP on
    16 inliers) through a link whose 90 matches fit the true and the wrong pose within 0.4 px; the frames the
    incremental chain had registered, each tracked from its neighbours and checked as it was added, were right.
    Where every frame registered (the development seed: 30 of 30 at 0.63 deg, three frames re-registered) nothing
    changes.  recs: the final verdict's records, deferred frames included (updated and returned)."""
    n_rej = len(rejected)
    failed = [r["frame"] for r in recs if not r["registered"]]
    placed_late = set(placed_late)
    late = [r["frame"] for r in recs if r["registered"] and r["frame"] in placed_late]
    if not failed or not late or not false_matches_abound(n_rej, n_edges, share):
        return recs
    why = (f"placed at the end by re-registration in a scene where {n_rej} of {n_rej + n_edges} verified match sets "
           f"({100 * n_rej / (n_rej + n_edges):.0f} %) disagree with the poses (repetitive texture or a symmetric "
           f"scene makes false match sets) and frames {_span(sorted(failed))} failed: such a placement can rest on "
           f"false matches that agree with each other (--set false_match_share=0 keeps it)")
    for r in recs:
        if r["frame"] in late:
            r.update(registered=False, reason=why)
    return connected_check(recs, weak_below, link_max_px=link_max_px, contest_px=contest_px)


def quality_from_state(state: dict, Ks, cfg, with_parts: bool = False):
    """:meth:`Optimiser.quality` of a checkpoint (``Optimiser.state_dict()``): judge a finished or stopped run again
    with the current checks and ``cfg``'s thresholds.  Ks [N,3,3] (numpy or tensor).  Every processed frame
    (training and held-out) is judged; the deferred ones are listed as never registered.  -> the records, and
    with ``with_parts`` also the other parts (:func:`other_parts`): (records, parts)."""
    P = state["poses"]
    c2w = compose_update(P["base"], P["xi"]).detach()
    Ks = torch.as_tensor(np.asarray(Ks), dtype=c2w.dtype)
    edges = [tuple(e) for e in state["edges"]] + [tuple(e) for e in state.get("test_edges", [])]
    frames = sorted(set(state["active"]) | {b for _, b in state.get("test_edges", [])})
    dens = state.get("densified", {})
    sparse = {k: tuple(t[:dens[k]] for t in v) if k in dens else v for k, v in state["pairs"].items()}
    if state["config"].get("matcher") in JUDGED_BY_SIFT:  # judged by the SIFT matches the run kept for its checks
        none = (torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0))
        sparse = {k: state.get("judge", {}).get(k, none) for k in state["pairs"]}
    recs = judge_registration(c2w, Ks, sparse, edges, frames, cfg, state.get("rejected", {}))
    recs += [{"frame": int(k), "matches": 0, "edges": [], "registered": False,
              "reason": f"deferred and never registered: {why}"} for k, why in state.get("deferred", {}).items()]
    late = {k for k, v in state.get("init_info", {}).items() if REREGISTERED in (v or "")}
    rejected = state.get("rejected", {})
    recs = false_match_check(recs, len(state["edges"]), rejected, cfg.false_match_share, late,
                             cfg.link_min_matches, link_max_px(cfg), link_contest_px(cfg))
    recs = sorted(recs, key=lambda r: r["frame"])
    if not with_parts:
        return recs
    abound = false_matches_abound(len(rejected), len(state["edges"]), cfg.false_match_share)
    return recs, ([] if abound else other_parts(c2w, Ks, sparse, edges, recs, cfg, rejected))


@dataclass
class Stage:
    """One stage of the schedule as data: which poses move, which losses count, for how long and how fast.
    Every stage (the paper's, the held-out frames', the baselines') is one of these, run by
    :meth:`Optimiser.run_stage`."""

    name: str  # 'init', 'track', 'window', 'global', 'post', 'refit', 'track_test', 'test_time' or 'barf' (the log)
    frame: int  # the frame the stage belongs to (in the log)
    iters: int  # Adam iterations
    poses: list  # frames whose poses move (never the gauge frame)
    frames: list  # frames whose edges enter the correspondence terms (and whose rays L_photo draws by default)
    field: bool  # whether the field (and the tracks' points) move
    lr_pose: float  # pose learning rate (constant unless ``decay`` is set)
    photo_frames: list | None = None  # frames L_photo's rays come from instead of ``frames``
    fix_rot: tuple = ()  # frames whose rotations stay fixed (the paper's init)
    alpha: float | None = None  # coarse-to-fine weight, constant over the stage (None: every frequency)
    ramp: object = None  # u in [0, 1] -> alpha, replacing ``alpha`` (post optimisation's BARF ramp)
    decay: object = None  # u in [0, 1] -> (field lr, pose lr) (post optimisation's exponential decay)
    edges: list | None = None  # edges replacing the training ones (a held-out frame's own)

    def describe(self) -> str:
        """One line: what moves, what the loss covers, how long."""
        lr = "decaying" if self.decay else f"{self.lr_pose:g}"
        a = "ramp" if self.ramp else ("all" if self.alpha is None else f"{self.alpha:g}")
        return (f"{self.name:<10} frame {self.frame:>3}: poses {_span(self.poses)}, field "
                f"{'trained' if self.field else 'frozen'}, losses over {_span(self.frames)}"
                f"{f' (rays of {_span(self.photo_frames)})' if self.photo_frames is not None else ''}, "
                f"{self.iters} its, pose lr {lr}, c2f alpha {a}")


def _span(frames) -> str:
    """Frame indices for a message: '[0, 24..29] (7)' (runs of three or more as a..b, the count after more than
    three), 'none' when empty."""
    f = sorted(int(k) for k in frames)
    if len(f) <= 3:
        return "none" if not f else str(f)
    runs, start = [], 0
    for n in range(1, len(f) + 1):
        if n == len(f) or f[n] != f[n - 1] + 1:
            run = f[start:n]
            runs += [f"{run[0]}..{run[-1]}"] if len(run) >= 3 else [str(k) for k in run]
            start = n
    return f"[{', '.join(runs)}] ({len(f)})"


class Optimiser:
    """The CT-NeRF schedule over one image sequence (paper §3.3-3.5).

    images [N,H,W,3] (training resolution), K [3,3] (shared) or [N,3,3] (per frame), cfg: Config,
    matcher(i, j) -> (q, p, conf) in training-resolution pixels.  Its state is explicit: ``poses``, the ``field``,
    the matches (``pairs``) and the ``edges`` between frames, the ``tracks`` and their ``points``, and the frames
    registered so far (``active``).  The schedule is made of stages named after the paper's concepts, each a
    :class:`Stage` (``track_stage(i)``, ``window_stage(i)``, ...) run by :meth:`run_stage`; the baselines
    (:class:`CFNeRF`, :class:`BARF`) are subclasses that change only what differs.
    """

    def __init__(self, images, K, cfg, matcher, callback=None, gt_depth=None, names=None, dense_matcher=None,
                 judge_matcher=None):
        self.cfg = cfg = resolve_background(cfg, images)  # 'auto' decided from the images, once
        self.dev = torch.device(cfg.device)
        self.images = torch.as_tensor(np.asarray(images), dtype=torch.float32, device=self.dev)
        self.N, self.H, self.W = self.images.shape[:3]
        K = np.asarray(K, np.float64)
        self.Ks_np = np.repeat(K[None], self.N, 0) if K.shape == (3, 3) else K.copy()  # [N,3,3]
        if self.Ks_np.shape != (self.N, 3, 3):
            raise ValueError(f"K must be [3,3] or [{self.N},3,3], got {K.shape}")
        self.Ks = torch.as_tensor(self.Ks_np, dtype=torch.float32, device=self.dev)  # [N,3,3]
        self.matcher = matcher
        self.dense_matcher = dense_matcher or self._dense_on_training_images  # (i, j) -> like matcher; weak links
        self.judge_matcher = judge_matcher or self._sift_on_training_images  # (i, j) -> SIFT matches for the checks
        self.band = contour_band(self.images.cpu().numpy(), cfg.contour_px)[0]  # [N,H,W] bool, or None
        self.callback = callback
        self.gt_depth = gt_depth  # diagnostics only (never a training signal)
        self.names = names  # frame labels for warnings (default "frame <index>")
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.field = make_field(cfg).to(self.dev)
        self.field_opt = torch.optim.Adam(self.field.parameters(), cfg.lr_field)
        self.poses = Poses(self.N).to(self.dev)
        self.box = self.scene_box()
        self.near, self.far = cfg.near, cfg.far
        self.train, self.test = split_frames(self.N, cfg.test_every)
        self.pairs: dict = {}  # (i, j) -> (q, p, conf) tensors, i < j
        self.densified: dict = {}  # (i, j) -> how many of its matches are sparse (those first, then dense ones)
        self.judge: dict = {}  # (i, j) -> its SIFT matches, what the checks judge by when cfg.matcher is 'dense'
        self.edges: list = []  # [(i, j)] used in the reprojection loss
        self.rejected: dict = {}  # (i, j) -> median Sampson px: edges dropped as false match sets (prune_edges)
        self.twoview_cache: dict = {}  # (i, j) -> their matches' own two-view error (px), fitted once (quality)
        self.test_edges: list = []  # edges from held-out frames to training frames (test-time posing only)
        self.init_info: dict = {}  # frame -> how its pose was started
        self.rel_rot: dict = {}  # (a, b) -> the edge's essential-matrix relative rotation [3,3] (or None)
        self.step_callback = None  # step_callback(stage, frame, iteration, photo, reproj, optimiser) per iteration
        self.tracks: Tracks | None = None  # multi-view tracks of the posed frames (sparse BA), rebuilt per frame
        self.points: nn.Parameter | None = None  # [tracks.n, 3] their 3D points, optimised with the poses
        self.points_opt = None
        self.point_angle: torch.Tensor | None = None  # [tracks.n] their triangulation angles (deg)
        self.bounds_note: str | None = None  # a change of the bounds, for the next log entry (check_bounds)
        self._drawn_from = None  # the edge set whose matches are concatenated for drawing (see draw)
        self._edge_tracks = None  # (edges, their match tuples, Tracks): what edge_tracks last built
        self._ba_tracks = None  # (the edge_tracks they came from, Tracks): what ba_tracks last built
        self.active: list = []  # training frames registered so far, in the order they joined
        self.keyframes: list | None = None  # the training frames that join the chain (choose_keyframes); None: all
        self.deferred: dict = {}  # frame -> why it failed its check (retried later; unregistered if it never passes)
        self.since_retry = 0  # frames registered since the deferred ones were last retried
        self.done_frames = 0  # how many frames of the sequence have been processed
        self.log: list = []
        self.stage_count = 0
        self.finished = False
        self.parts: list | None = None  # the other parts (solve_parts; None until the run finished)

    # ------------------------------------------------------------------ correspondences
    def pair(self, i: int, j: int):
        """Matches of frames (i, j) with M_sparse selection; cached in memory (and on disk by the matcher)."""
        key = (min(i, j), max(i, j))
        if key not in self.pairs:
            self.pairs[key] = self._matched(key)
        q, p, c = self.pairs[key]
        return (q, p, c) if (i, j) == key else (p, q, c)

    def _matched(self, key: tuple):
        """The matcher's matches of pair ``key`` (i < j) with M_sparse selection, as tensors."""
        return self._selected(self.matcher(*key))

    def _selected(self, matches: tuple):
        """M_sparse selection (:func:`select_sparse`) of a matcher's (q, p, conf), as tensors."""
        return _pair_tensors(*select_sparse(*matches, self.cfg.n_m, self.cfg.t_m, seed=self.cfg.seed))

    def peek_pair(self, i: int, j: int):
        """:meth:`pair` without keeping it (the choice of keyframes looks at pairs the chain may never use; the
        matcher's disk cache makes a second look cheap)."""
        key = (min(i, j), max(i, j))
        if key in self.pairs:
            return self.pair(i, j)
        q, p, c = self._matched(key)
        return (q, p, c) if (i, j) == key else (p, q, c)

    def _sift_on_training_images(self, i: int, j: int):
        from ctnerf_lite.matchers import match

        im = lambda k: self.images[k].cpu().numpy()  # noqa: E731
        return match(im(i), im(j), "sift", upsample_below=self.cfg.match_upsample_below)

    def _dense_on_training_images(self, i: int, j: int):
        from ctnerf_lite.matchers import match

        im = lambda k: self.images[k].cpu().numpy()  # noqa: E731
        return match(im(i), im(j), "dense", upsample_below=self.cfg.match_upsample_below, min_eig=DENSE_MIN_EIG)

    def densify(self, i: int, j: int) -> int:
        """Add dense matches (``dense_matcher``: DIS optical flow, checked both ways and against the epipolar
        geometry) to pair (i, j)'s sparse ones, which stay first so their keypoints still chain into tracks.
        They join the losses (tracks, L_rp, epipolar); the registration checks count and judge only the sparse
        ones (:meth:`sparse_pairs`): dense flow can agree with a wrong pose (measured on synth_weak: judged on
        its dense matches too, 23 of 30 frames passed at 134 deg).  Once per pair.  -> how many were added."""
        key = (min(i, j), max(i, j))
        if key in self.densified or self.cfg.matcher == "dense":
            return 0
        q0, p0, c0 = self.pair(*key)
        q, p, c = self._selected(self.dense_matcher(*key))
        self.pairs[key] = (torch.cat([q0, q]), torch.cat([p0, p]), torch.cat([c0, c]))
        self.densified[key] = len(q0)
        self.rel_rot.pop(key, None)
        self._drawn_from = None  # the concatenated draw buffers hold the old matches
        return len(q)

    def judged_pair(self, key: tuple):
        """Pair ``key``'s SIFT matches (``judge_matcher``, M_sparse selection), once per pair: what the checks
        judge by when cfg.matcher is 'dense' (:data:`JUDGED_BY_SIFT`), whose flow can agree with a wrong pose
        (measured on synth_weak with ``--matcher dense``: judged on the flow, 17 of 30 frames were written out at
        98 deg)."""
        if key not in self.judge:
            self.judge[key] = self._selected(self.judge_matcher(*key))
        return self.judge[key]

    def sparse_pairs(self) -> dict:
        """The pairs' sparse (keypoint) matches only, without the dense ones of :meth:`densify` (and, when
        cfg.matcher is 'dense', their SIFT matches instead, :meth:`judged_pair`): what the registration checks
        judge a frame by."""
        if self.cfg.matcher in JUDGED_BY_SIFT:
            return {k: self.judged_pair(k) for k in self.pairs}
        return {k: tuple(t[:self.densified[k]] for t in v) if k in self.densified else v for k, v in self.pairs.items()}

    def n_sparse(self, i: int, j: int) -> int:
        """How many sparse matches pair (i, j) has (what the checks count)."""
        key = (min(i, j), max(i, j))
        if self.cfg.matcher in JUDGED_BY_SIFT:
            return len(self.judged_pair(key)[0])
        return self.densified.get(key, len(self.pair(i, j)[0]))

    def add_edges(self, i: int, into: list | None = None, wide: bool = False):
        """Edges from frame i to posed training frames, following cfg.edges (appended to ``into``, each as (a, b)
        with a < b).  ``wide``: the retry ladder's rung, every posed frame (nearest first) with enough matches."""
        into = self.edges if into is None else into
        have = {e for e in into if i in e}
        if wide:
            cands = sorted((k for k in self.active if k != i), key=lambda k: (abs(k - i), -k))
            for k in cands:
                e = (min(k, i), max(k, i))
                if e not in have and len(self.pair(k, i)[0]) >= self.cfg.min_loop_matches:
                    into.append(e)
            return
        keys, between = self.keyset, self.is_between(i)
        prev = sorted(k for k in self.active if k < i and (between or k in keys))  # a keyframe links to keyframes
        if not prev:
            return
        firsts = [prev[-1]]  # the chain's own links: always kept
        if between:  # a frame between keyframes links to the next one too, and to its previous keyframe
            firsts += [k for k in sorted(self.active) if k > i and k in keys][:1]
        last_key = [k for k in prev if k in keys][-1:] if between else []
        cands = list(firsts)
        if self.cfg.edges in ("near", "loop"):
            cands += prev[-3:-1][::-1] + last_key
        if self.cfg.edges == "loop":
            cands += [k for k in prev[:-3] if k % 4 == 0]
        near = set(prev[-3:]) | set(firsts) | set(last_key)
        for k in dict.fromkeys(cands):
            e = (min(k, i), max(k, i))
            q, _, _ = self.pair(k, i)
            if k in firsts and 0 < len(q) < self.cfg.dense_below and self.densify(k, i):
                q, _, _ = self.pair(k, i)  # a weak link to the nearest posed frame: dense matches join
            if e in have:
                continue
            if k in firsts:
                if len(q) == 0:
                    if not self.cfg.defer:
                        warnings.warn(f"frame {i}: no correspondences with frame {k}; it is tracked by the "
                                      f"photometric loss alone", stacklevel=2)
                    continue
                into.append(e)
            elif len(q) >= (self.cfg.min_edge_matches if k in near else self.cfg.min_loop_matches):
                into.append(e)

    def relative_rotation(self, a: int, b: int):
        """The relative rotation R_a^T R_b that edge (a, b)'s verified matches give (USAC essential matrix, from
        :func:`essential_init`); None when fewer than cfg.min_edge_matches inliers support one.  Cached."""
        if (a, b) not in self.rel_rot:
            r = self.two_view(a, b)
            ok = r is not None and r[2] >= max(self.cfg.min_edge_matches, 8)
            self.rel_rot[(a, b)] = torch.as_tensor(r[0][:3, :3], dtype=torch.float32, device=self.dev) if ok else None
        return self.rel_rot[(a, b)]

    def rotation_term(self, edges: list) -> torch.Tensor:
        """cfg.rot_weight x mean :func:`relative_rotation_error` over ``edges`` that have a measured rotation."""
        have = [(a, b) for a, b in edges if self.relative_rotation(a, b) is not None]
        if not have:
            return torch.zeros(())
        a, b = torch.as_tensor([e[0] for e in have]), torch.as_tensor([e[1] for e in have])
        Rab = torch.stack([self.rel_rot[e] for e in have])
        err = relative_rotation_error(self.poses(a)[:, :3, :3], self.poses(b)[:, :3, :3], Rab, self.cfg.rot_huber_deg)
        return self.cfg.rot_weight * err.mean()

    def edges_of(self, i: int, edges=None) -> list:
        """The frames that share an edge with frame i (nearest first)."""
        nb = {a if b == i else b for a, b in (self.edges if edges is None else edges) if i in (a, b)}
        return sorted(nb, key=lambda k: (abs(k - i), -k))

    def scene_box(self) -> SceneBox:
        """The configured scene box: cfg.box_radius around the point one unit in front of the first camera."""
        return SceneBox(torch.tensor([0.0, 0.0, 1.0]), self.cfg.box_radius, self.cfg.contract,
                        spacing=self.spacing(False))

    def spacing(self, object_box: bool) -> str:
        """Depth spacing of the rays: cfg.spacing, 'auto' resolved to 'log' for the configured scene bounds (a
        room: fine steps far away as well as near) and 'inverse' for an object box (see README, levers)."""
        if self.cfg.spacing != "auto":
            return self.cfg.spacing
        return "inverse" if object_box else "log"

    # ------------------------------------------------------------------ losses
    def alpha_incremental(self):
        return self.cfg.c2f_incremental * self.field.levels

    uses_correspondences = property(lambda self: self.cfg.use_reproj)  # False: photometric only (--no-reproj)

    def losses(self, s: Stage, alpha):
        """One iteration's loss for stage ``s``: L_photo over rays of its frames, plus (when the method uses
        correspondences) the terms over the edges inside ``s.frames``.  -> (loss, L_photo value, L_rp value)."""
        l_photo, loss = self.photometric_term(s.frames if s.photo_frames is None else s.photo_frames, alpha)
        l_rp = torch.zeros(())
        if self.uses_correspondences:
            fs = set(s.frames)
            edges = [e for e in (self.edges if s.edges is None else s.edges) if e[0] in fs and e[1] in fs]
            loss, l_rp = self.correspondence_terms(loss, edges, alpha)
            loss = loss + self.sparse_terms(fs, alpha)
        return loss, float(l_photo.detach()), float(l_rp.detach())

    def photometric_term(self, frames: list, alpha):
        """L_photo over cfg.batch_rays random pixels of ``frames`` + the field's regularisers.
        -> (L_photo, L_photo + regularisers)."""
        cfg = self.cfg
        fi, uv, (r, c) = random_pixels(self.N, self.W, self.H, cfg.batch_rays, self.gen, frames)
        o, d = pixel_rays(uv, self.poses(fi), self.Ks[fi])
        out = render_rays(self.field, o, d, self.box, self.near, self.far, cfg.n_samples, alpha, True, cfg.white_bg,
                          self.gen)
        l_photo = photometric_loss(out["rgb"], self.images[fi, r, c])
        return l_photo, l_photo + regularisers(self.field, out, self.near, self.far, cfg)

    def correspondence_terms(self, loss: torch.Tensor, edges: list, alpha):
        """``loss`` + the paper's L_rp (rendered depth, cfg.reproj_weight) and the epipolar term
        (cfg.epipolar_weight) over N_s correspondences drawn from both directions of ``edges``, + the
        relative-rotation term (cfg.rot_weight).  -> (loss, L_rp value)."""
        cfg = self.cfg
        l_rp = torch.zeros(())
        if (cfg.reproj_weight > 0 or cfg.epipolar_weight > 0) and edges:
            both = [(a, b) for a, b in edges] + [(b, a) for a, b in edges]  # both directions of each edge
            drawn = self.draw(both)
            if drawn is not None:
                q, p, cc, j1, j2 = drawn
                P1, P2, K1, K2 = self.poses(j1), self.poses(j2), self.Ks[j1], self.Ks[j2]
                if cfg.reproj_weight > 0:
                    l_rp, _, _ = reprojection_loss(self.field, q, p, cc, P1, P2, K1, self.box, self.near, self.far,
                                                   cfg.n_samples, alpha, cfg.reproj_cap, self.gen, K2=K2)
                    loss = loss + cfg.reproj_weight * l_rp
                if cfg.epipolar_weight > 0:
                    loss = loss + cfg.epipolar_weight * epipolar_error(q, p, cc, P1, P2, K1, cfg.reproj_cap, K2)
        if cfg.rot_weight > 0 and edges:
            loss = loss + self.rotation_term(edges)
        return loss, l_rp

    def draw(self, both: list):
        """N_s matches from each directed edge (a, b) of ``both``, or (N_s below one and not
        cfg.draw_every_edge) one from each of n_s_total edges picked at random: the draws of
        :func:`draw_correspondences` (the same random numbers), gathered at once from the edges' matches
        concatenated once per edge set (a long sequence has thousands of edges; per-edge indexing in Python
        dominated global BA).
        -> (q [M,2] in frame a, p [M,2] in frame b, conf [M], a [M], b [M]) or None when no edge has matches."""
        key = tuple(both)
        if self._drawn_from is None or self._drawn_from[0] != key:
            ms = [self.pair(a, b) for a, b in both]
            sizes = torch.as_tensor([len(m[0]) for m in ms], dtype=torch.long)  # [E]
            offsets = torch.cumsum(sizes, 0) - sizes  # [E]
            cat = [torch.cat([m[n] for m in ms]) for n in range(3)]  # q [S,2], p [S,2], conf [S]
            ends = torch.as_tensor(both, dtype=torch.long).reshape(-1, 2)  # [E, 2]
            self._drawn_from = (key, sizes, offsets, torch.nonzero(sizes)[:, 0], *cat, ends)
        _, sizes, offsets, nz, Q, P, C, ends = self._drawn_from
        if len(nz) == 0:
            return None
        n_s = max(1, self.cfg.n_s_total // len(both))
        if n_s == 1 and len(nz) > self.cfg.n_s_total and not self.cfg.draw_every_edge:  # a long run's global BA
            picked, k = _pick_edges(sizes[nz], self.cfg.n_s_total, self.gen)
            e = nz[picked]
            idx = offsets[e] + k
        else:
            sz, off = sizes.tolist(), offsets.tolist()
            idx = torch.cat([torch.randint(0, sz[k], (n_s,), generator=self.gen) + off[k] for k in nz.tolist()])
            e = nz.repeat_interleave(n_s)
        return Q[idx], P[idx], C[idx], ends[e, 0], ends[e, 1]

    def sparse_terms(self, frames: set, alpha) -> torch.Tensor:
        """Beyond the paper: sparse BA over track observations in ``frames`` (points and poses; depth-free) and
        DS-NeRF-style depth supervision of the field by the triangulated points (points held fixed there)."""
        cfg, T = self.cfg, self.tracks
        if T is None or T.n == 0 or (cfg.ba_weight <= 0 and cfg.ds_weight <= 0):
            return torch.zeros(())
        idx = torch.nonzero(torch.isin(T.frame, torch.as_tensor(sorted(frames), dtype=torch.long)))[:, 0]
        if len(idx) == 0:
            return torch.zeros(())
        sel = idx[torch.randint(0, len(idx), (cfg.ba_obs,), generator=self.gen)]
        f = T.frame[sel]
        P, K = self.poses(f), self.Ks[f]
        loss = torch.zeros(())
        if cfg.ba_weight > 0:
            loss = loss + cfg.ba_weight * sparse_ba_loss(self.points, T, sel, P, K, cfg.ba_huber_px)
        if cfg.ds_weight > 0:
            k = min(cfg.ds_rays, len(sel))
            o, d = pixel_rays(T.uv[sel[:k]], P[:k], K[:k])
            z = render_rays(self.field, o, d, self.box, self.near, self.far, cfg.n_samples, alpha, True,
                            generator=self.gen)["depth"]
            _, zp = project(self.points[T.track[sel[:k]]].detach(), P[:k], K[:k])
            ok = zp > 1e-3
            e = (z - zp).abs() / zp.clamp_min(1e-3)  # relative depth error at the track pixels [k]
            if cfg.ds_weighted and ok.any():
                w = self.ds_weights(sel[:k], P[:k], K[:k])[ok]
                loss = loss + cfg.ds_weight * (w * e[ok]).sum() / w.sum().clamp_min(1e-12)
            elif ok.any():
                loss = loss + cfg.ds_weight * e[ok].mean()
        return loss

    @torch.no_grad()
    def ds_weights(self, obs: torch.Tensor, P: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
        """Confidence of a track's point as a depth target at observations ``obs`` [S] (seen with poses P, K):
        its triangulation angle relative to cfg.ds_angle_deg (capped at 1; a narrow baseline gives an uncertain
        depth) times a Cauchy weight 1 / (1 + (r / ba_huber_px)^2) of its reprojection residual r there.  [S]"""
        T = self.tracks
        uv_hat, _ = project(self.points[T.track[obs]], P, K)
        r = (uv_hat - T.uv[obs]).norm(dim=-1)
        w_angle = (self.point_angle[T.track[obs]] / self.cfg.ds_angle_deg).clamp(max=1.0)
        return w_angle / (1.0 + (r / self.cfg.ba_huber_px) ** 2)

    def edge_tracks(self) -> Tracks:
        """:func:`build_tracks` of every training edge, kept until the edges or their matches change: it is asked
        for several times a frame, and a long run's match graph holds a million matches (a 300-frame walk)."""
        ms = [self.pairs.get((min(a, b), max(a, b))) for a, b in self.edges]
        c = self._edge_tracks
        if c is None or c[0] != self.edges or len(c[1]) != len(ms) or any(x is not y for x, y in zip(c[1], ms)):
            self._edge_tracks = (list(self.edges), ms, build_tracks(self.pairs, self.edges))
        return self._edge_tracks[2]

    def ba_tracks(self) -> Tracks:
        """The tracks the Levenberg-Marquardt solves (:meth:`lm_ba`: the final BA, its restart, re-registration)
        fit: :meth:`edge_tracks` without the matches in either image's contour band (cfg.contour_px,
        :func:`contour_band`; the same tracks where there is no band).  A contour keypoint is a few tenths of a pixel
        off a fixed point where the surface is smooth (the silhouette slides): harmless to chaining, to the stages'
        losses and to the checks, which work at 0.5-3 px, but a bias to solves that fit the poses to a tenth of a
        pixel (held-out synth_smallsteps at seed 1713: that BA started at the truth ended 1.87 deg off with them,
        0.19 without).  Dropped from every loss and check instead, they cost lego_orbit its link 12-13 (median
        epipolar error 0.58 px on the matches left), splitting it into parts of 13 and 12 frames."""
        T = self.edge_tracks()
        if self.band is None:
            return T
        if self._ba_tracks is None or self._ba_tracks[0] is not T:
            pairs = {}
            for a, b in self.edges:
                key = (min(a, b), max(a, b))
                if key in self.pairs and len(self.pairs[key][0]):
                    q, p, c = self.pairs[key]
                    keep = torch.as_tensor(off_band(self.band[key[0]], self.band[key[1]], q.cpu().numpy(),
                                                             p.cpu().numpy()))
                    pairs[key] = (q[keep], p[keep], c[keep])
            self._ba_tracks = (T, build_tracks(pairs, self.edges))
        return self._ba_tracks[1]

    def update_tracks(self, posed: list):
        """Rebuild the tracks from every training edge and triangulate them from the ``posed`` frames (as
        incremental SfM re-triangulates after each registration); the points restart from the current poses."""
        if not self.cfg.tracks:
            return
        T = self.edge_tracks()
        X, valid, angle = triangulate_tracks(T, self.poses().detach(), self.Ks, posed, self.cfg.track_max_px,
                                             self.cfg.track_min_angle_deg, return_angle=True)
        keep = valid[T.track] if T.n else torch.zeros(0, dtype=torch.bool)
        new_id = torch.cumsum(valid.long(), 0) - 1
        self.tracks = Tracks(T.frame[keep], T.uv[keep], new_id[T.track[keep]] if T.n else T.track, int(valid.sum()))
        self.points = nn.Parameter(X[valid].to(self.dev))
        self.point_angle = angle[valid].to(self.dev)  # [tracks.n] triangulation angle (deg), for DS weights
        self.points_opt = torch.optim.Adam([self.points], self.cfg.lr_points)

    def check_bounds(self, i: int):
        """Beyond the paper: the bounds init chose (bounds='auto') are a guess from the first frames, checked
        against the tracks' points after frame i joined.  An object box: a room's wall seen face-on has an
        object's narrow depth range too; once more than cfg.object_max_outside of the points lie outside the box,
        the configured scene bounds (log spacing) replace it.  Scene bounds: once more than cfg.scene_max_outside
        lie outside the box (a far wall, a sky), contraction is switched on and far moves out to hold them.  The
        tri-plane field is resampled into the new box so that nothing it learnt is lost (the MLP field takes any
        coordinate: its box mapping stays, uncontracted, and only near / far and spacing change)."""
        cfg = self.cfg
        if self.points is None or len(self.points) < 50 or self.box.contract:
            return
        y = self.box.normalise(self.points.detach())  # [n, 3]
        share = float((y.abs() > 1).any(-1).float().mean())
        was = self.init_info.get("bounds", "fixed")
        if was.startswith("object") and share > cfg.object_max_outside:
            box = self.scene_box()
            center, radius, contract = box.center, box.radius, False
            near, far, spacing, why = cfg.near, cfg.far, box.spacing, "object box"
        elif not was.startswith(("object", "contracted", "extended")) and share > cfg.scene_max_outside:
            center, radius, contract = self.box.center, self.box.radius, True
            T = self.tracks
            _, z = project(self.points[T.track].detach(), self.poses(T.frame).detach(), self.Ks[T.frame])
            near, far, spacing, why = self.near, max(self.far, 1.2 * float(z.quantile(0.98))), self.box.spacing, \
                "scene box"
        else:
            return
        old = self.box
        new = SceneBox(torch.as_tensor(center, dtype=torch.float32), radius, contract, spacing=spacing)
        if isinstance(self.field, TriPlaneField):  # new plane coordinates -> old ones, per axis
            c_old = torch.as_tensor(old.center, dtype=torch.float32)
            scale = radius / old.radius / (new.inner if contract else 1.0)
            self.field.rebox(torch.full((3,), scale), (new.center - c_old) / old.radius, self.gen)
            for p in self.field.planes:
                self.field_opt.state.pop(p, None)  # Adam's moments belonged to the old texels
        else:  # the MLP has no box to leave (it is not masked outside it): only near / far and spacing change
            new = SceneBox(old.center, old.radius, False, spacing=spacing)
        self.box, self.near, self.far = new, near, far
        kind = "contracted" if new.contract else "extended" if contract else "scene"
        self.init_info["bounds"] = (f"{kind} from frame {i} ({share:.0%} of {len(y)} track points outside the "
                                    f"{why} of radius {old.radius:.2f}): box radius {new.radius:.2f}, near "
                                    f"{near:.2f}, far {far:.2f}")
        self.bounds_note = self.init_info["bounds"]

    # ------------------------------------------------------------------ one stage, given as data
    gauge_frame = 0  # the frame whose pose never moves (fixes the world frame); BARF has none

    def run_stage(self, s: Stage) -> dict:
        """Adam on the poses of ``s.poses`` (and the field and points when ``s.field``) for ``s.iters`` iterations
        of :meth:`losses`.  -> the stage's log entry."""
        t0 = time.perf_counter()
        self.poses.fold()
        movable = [k for k in s.poses if k != self.gauge_frame]
        pose_opt = torch.optim.Adam([self.poses.xi], s.lr_pose) if movable else None
        mask = torch.zeros(self.N, 6, device=self.dev)  # which pose coordinates move: [N, 6] (v, w)
        mask[movable] = 1
        for k in s.fix_rot:
            mask[k, 3:] = 0
        for p in self.field.parameters():
            p.requires_grad_(s.field)
        lp = lr = float("nan")
        for it in range(s.iters):
            u = it / max(s.iters - 1, 1)  # progress through the stage, for the schedules
            if s.decay is not None:
                self._set_lrs(pose_opt, *s.decay(u))
            loss, lp, lr = self.losses(s, s.alpha if s.ramp is None else s.ramp(u))
            if not torch.isfinite(loss):
                raise FloatingPointError(f"NaN/inf loss at frame {s.frame}, stage {s.name}, iteration {it} "
                                         f"(photometric {lp}, reprojection {lr}); the last checkpoint is intact")
            self._step(loss, s.field, pose_opt, mask)
            if self.step_callback:
                self.step_callback(s.name, s.frame, it, lp, lr, self)
        for p in self.field.parameters():
            p.requires_grad_(True)
        self.poses.fold()
        return self._log_stage(s, lp, lr, time.perf_counter() - t0)

    def _set_lrs(self, pose_opt, lr_field: float, lr_pose: float):
        for g in self.field_opt.param_groups:
            g["lr"] = lr_field
        for g in (pose_opt.param_groups if pose_opt else []):
            g["lr"] = lr_pose

    def _step(self, loss: torch.Tensor, train_field: bool, pose_opt, mask: torch.Tensor):
        """One gradient step: poses (masked to the stage's coordinates), then the field and the points."""
        if train_field:
            self.field_opt.zero_grad(set_to_none=True)
        if pose_opt:
            pose_opt.zero_grad(set_to_none=True)
        if self.points is not None:
            self.points.grad = None
        loss.backward()
        if pose_opt:
            self.poses.xi.grad.mul_(mask)
            pose_opt.step()
        if train_field:
            self.field_opt.step()
            if self.points_opt is not None and self.points.grad is not None:
                self.points_opt.step()  # the points move where the field does (not in tracking)

    def _log_stage(self, s: Stage, photo: float, reproj: float, seconds: float) -> dict:
        entry = {"frame": s.frame, "stage": s.name, "iterations": s.iters, "photo": photo, "reproj": reproj,
                 "seconds": round(seconds, 3)}
        if s.name in ("track", "track_test") and s.frame in self.init_info:
            entry["init"] = self.init_info[s.frame]
        if self.tracks is not None:
            entry["tracks"] = self.tracks.n
        if self.bounds_note:  # the bounds changed before this stage (check_bounds)
            entry["bounds"], self.bounds_note = self.bounds_note, None
        if s.name == "init":
            entry["bounds"] = self.init_info.get("bounds", f"fixed: box radius {self.box.radius:.2f}, "
                                                           f"near {self.near:.2f}, far {self.far:.2f}")
            if "loop" in self.init_info:
                entry["loop"] = self.init_info["loop"]
        entry.update(self.depth_diagnostic(s.frame))
        self.log.append(entry)
        self.stage_count += 1
        if self.callback:
            self.callback(entry, self)
        return entry

    @torch.no_grad()
    def depth_diagnostic(self, frame: int) -> dict:
        """Rendered-depth error at matched pixels of ``frame`` (relative, up to the run's scale), when GT depth exists;
        beside it ``depth_err_points``, the same error of the tracks' 3D points at the frame's track pixels: where the
        points are right and the rendered depth is not, the field is the limit, not the geometry.

        Each is :func:`depth_error_up_to_scale` over the frame's pixels.  A diagnostic only (it draws no random
        numbers).
        """
        if self.gt_depth is None or frame not in self.active:
            return {}
        qs = [self.pair(a, b)[0] for a, b in self.edges if a == frame][:2] + \
             [self.pair(b, a)[0] for a, b in self.edges if b == frame][:2]
        if not qs:
            return {}
        q = torch.cat(qs)[:512]
        o, d = pixel_rays(q, self.poses([frame] * len(q)), self.Ks[frame])
        z = render_rays(self.field, o, d, self.box, self.near, self.far, self.cfg.n_samples, self.alpha_incremental(),
                        False)["depth"].cpu().numpy()
        ij = np.clip(np.floor(q.cpu().numpy()).astype(int), 0, [self.W - 1, self.H - 1])
        gt = self.gt_depth[frame][ij[:, 1], ij[:, 0]]
        out = {"depth_err_matched": depth_error_up_to_scale(z, gt)}
        T = self.tracks
        if T is not None and T.n and self.points is not None:
            o = T.frame == frame
            if o.any():
                _, zp = project(self.points.detach()[T.track[o]], self.poses([frame] * int(o.sum())),
                                self.Ks[frame].expand(int(o.sum()), 3, 3))
                ij = np.clip(np.floor(T.uv[o].cpu().numpy()).astype(int), 0, [self.W - 1, self.H - 1])
                gp, zp = self.gt_depth[frame][ij[:, 1], ij[:, 0]], zp.cpu().numpy()
                front = zp > 0
                if front.any():
                    out["depth_err_points"] = depth_error_up_to_scale(zp[front], gp[front])
        return out

    # ------------------------------------------------------------------ keyframes (beyond the paper)
    @property
    def keys(self) -> list:
        """The training frames that join the chain, in order (every training frame until chosen)."""
        return self.train if self.keyframes is None else self.keyframes

    @property
    def keyset(self) -> set:
        return set(self.keys)

    def is_between(self, i: int) -> bool:
        """Is training frame i one between keyframes (registered on them, tracked only)?"""
        return self.keyframes is not None and i not in self.keyframes and i in self.train

    def choose_keyframes(self) -> list:
        """Keyframes by parallax (cfg.keyframe_min_deg), for a sequence that moves like a video: when the median
        consecutive pair of training frames is triangulated at less than cfg.keyframe_min_deg
        (:func:`two_view_parallax`; a pair with matches but no two-view solution counts as no parallax).  Then from
        the first training frame, the next keyframe is the first later one whose pair with the last keyframe
        reaches cfg.keyframe_min_deg, or the last before the overlap runs out (cfg.keyframe_min_overlap), or the one
        cfg.keyframe_max_gap frames on, or the last training frame.  Otherwise, and with fewer than N_init + 1
        keyframes, every frame is one: a single pair's two-view angle can read low where the pair does have
        parallax (a small object, whose rotation and translation the essential matrix confuses: synth_smallsteps'
        2 deg steps read 0.2-0.5 deg in 4 of 39 pairs; made keyframes one by one, its error went 0.71 -> 0.96 deg),
        and the chain handles a few such steps.  Logged as a 'keyframes' entry.  -> the keyframes."""
        cfg, fr = self.cfg, self.train
        seen: dict = {}

        def look(k, j):  # -> (matches, median angle or None), once per pair
            if (k, j) not in seen:
                q, p, _ = self.peek_pair(k, j)
                r = two_view_parallax(q.numpy(), p.numpy(), self.Ks_np[k], self.Ks_np[j]) if len(q) >= 8 else None
                seen[(k, j)] = (len(q), round(r[0], 2) if r else None)
            return seen[(k, j)]

        keys, video, med, cons, chosen = list(fr), False, None, [], []
        if cfg.keyframe_min_deg > 0:
            cons = [look(a, b) for a, b in zip(fr[:-1], fr[1:])]
            vals = [v or 0.0 for m, v in cons if m >= cfg.defer_min_matches]
            med = float(np.median(vals)) if vals else None
            video = med is not None and med < cfg.keyframe_min_deg
        if video:
            keys, ref, cand, n = [fr[0]], None, None, 1
            while n < len(fr):
                k, j = keys[-1], fr[n]
                m, ang = look(k, j)
                chosen.append([k, j, ang])
                ref = m if ref is None else ref
                kept = m >= max(cfg.keyframe_min_overlap * ref, cfg.defer_min_matches)
                if not kept and cand is not None:  # the overlap runs out at j: the last frame that kept it
                    keys.append(cand)
                    ref, cand = None, None
                    continue
                if not kept or (ang or 0.0) >= cfg.keyframe_min_deg or j == fr[-1] or j - k >= cfg.keyframe_max_gap:
                    keys.append(j)
                    ref, cand = None, None
                else:
                    cand = j
                n += 1
        enough = len(keys) >= cfg.n_init + 1
        self.keyframes = keys if enough and len(keys) < len(fr) else None
        entry = {"frame": fr[0], "stage": "keyframes", "iterations": 0, "photo": float("nan"),
                 "reproj": float("nan"), "seconds": 0.0, "keyframes": list(self.keys),
                 "consecutive_parallax_deg": [v for _, v in cons], "consecutive_parallax_deg_median": med,
                 "parallax_deg": chosen}  # [last keyframe, frame, angle] as the choice went
        if not enough:
            entry["note"] = (f"only {len(keys)} keyframes at {cfg.keyframe_min_deg:g} deg of parallax (< N_init + 1): "
                             f"every frame is one")
        self.log.append(entry)
        return self.keys

    def register_between(self, upto: int):
        """Register the frames between keyframes that lie before frame ``upto`` and are not yet posed or deferred:
        each on its neighbours and the keyframes on either side (:meth:`add_edges`), tracked only (the field
        frozen); global BA and post then refine them with the rest.  One that fails its check is deferred."""
        for j in [k for k in self.train if k < upto and self.is_between(k)]:
            if j in self.active or j in self.deferred:
                continue
            rec = self.register(j)
            if rec["registered"]:
                self.update_tracks(self.active)
            else:
                self.defer(j, rec["reason"])

    # ------------------------------------------------------------------ the stages
    def initialise(self):
        """Init on the first N_init keyframes: translations (and the field) optimised, rotations fixed."""
        cfg = self.cfg
        init = self.keys[:cfg.n_init]
        self.active = list(init)

        # each frame is placed from an earlier-placed one by their essential matrix: a chain along the sequence
        chain = [(init[n - 1], k) for n, k in enumerate(init[1:], 1)]
        rels = {e: self.two_view(*e) for e in chain}
        if cfg.init_rot == "essential" and cfg.init_loop_deg > 0 and len(init) >= 3:
            chain = self.init_loop_chain(init[:3], rels) + chain[2:]
        scale = 1.0
        # the run's unit: the median depth of the first placed pair's triangulated matches (RGB only)
        first = rels[chain[0]] if chain else None
        if first is not None:
            scale = 1.0 / first[1]
            b = object_bounds(first[3] * scale, cfg.box_radius) if cfg.bounds == "auto" else None
            if b is not None:
                self.box = SceneBox(torch.tensor(b[0], dtype=torch.float32), b[1], cfg.contract,
                                    spacing=self.spacing(True))
                self.near, self.far = min(b[2], cfg.far), min(b[3], cfg.far)
                self.init_info["bounds"] = f"object: box radius {b[1]:.2f} at {np.round(b[0], 2).tolist()}, " \
                                           f"near {self.near:.2f}, far {self.far:.2f}"
        placed = {init[0]: torch.eye(4)}
        for a, k in chain:
            rel = rels[(a, k)]
            prev = placed[a]
            c2w = prev.clone()
            if rel is not None:
                R_rel = torch.tensor(rel[0][:3, :3], dtype=torch.float32)
                t_rel = torch.tensor(rel[0][:3, 3], dtype=torch.float32) * scale
                if cfg.init_rot == "essential":
                    c2w[:3, :3] = prev[:3, :3] @ R_rel
                c2w[:3, 3] = prev[:3, 3] + prev[:3, :3] @ t_rel
            self.poses.set(k, c2w)
            placed[k] = c2w
        for k in init[1:]:
            self.add_edges(k)
        self.update_tracks(init)
        self.done_frames = init[-1] + 1
        self.run_stage(self.init_stage())
        if sum(len(self.prune_edges(k)) for k in init):  # an init edge that disagrees with the others: out
            self.update_tracks(init)

    def init_loop_chain(self, f3: list, rels: dict) -> list:
        """Beyond the paper (cfg.init_loop_deg): the chain that places the first three frames f3 = [a, b, c].

        Their three two-view solutions close a loop; when its rotations disagree by more than cfg.init_loop_deg,
        one of them is wrong (planar or repetitive texture can give a confident wrong essential matrix, which
        then fixes the gauge and every later frame).  The edge whose matches the other two edges' rotation
        explains best (:func:`init_loop`) is left out: (a,b) -> place c from a, then b from c; (b,c) -> b and c
        both from a; (a,c) -> the sequence chain, unchanged.  ``rels`` gains the edges used.  -> [(from, to)]."""
        a, b, c = f3
        chain = [(a, b), (b, c)]
        fresh = [d for d in (self.pairs, self.judge) if (a, c) not in d]
        rels[(a, c)] = self.two_view(a, c)

        def keep(note):  # the chain as without the check, and the run too: (a, c)'s matches are left for later
            self.init_info["loop"] = note
            for d in fresh:  # (the pairs' order decides how matches are drawn, so it stays as it was)
                d.pop((a, c), None)
            rels.pop((a, c), None)
            return chain

        if any(rels[e] is None for e in ((a, b), (b, c), (a, c))):
            return keep("not checked: an edge of the first three frames has no two-view solution")
        sparse = self.sparse_pairs()
        pairs = {e: tuple(t.numpy() for t in sparse[e][:2]) for e in ((a, b), (b, c), (a, c))}
        res = init_loop({e: rels[e][0] for e in pairs}, pairs, self.Ks_np)
        lost = ", ".join(f"{e[0]}-{e[1]} {v:.0%}" for e, v in res["loss"].items())
        note = f"loop {res['loop_deg']:.1f} deg (inliers lost under the other edges' rotation: {lost})"
        if res["loop_deg"] <= self.cfg.init_loop_deg:
            return keep(note + f"; within {self.cfg.init_loop_deg:g}: chain kept")
        d = res["drop"]
        if d == (a, c):
            return keep(note + f"; edge {a}-{c} left out: chain kept")
        self.init_info["loop"] = note + f"; edge {d[0]}-{d[1]} left out"
        if d == (a, b):
            inv = rels[(b, c)]
            rels[(c, b)] = (torch.linalg.inv(torch.as_tensor(inv[0], dtype=torch.float64)).numpy(),) + inv[1:]
            return [(a, c), (c, b)]
        return [(a, b), (a, c)]  # (b, c) left out

    def two_view(self, a: int, b: int):
        """Frames (a, b)'s essential-matrix solution (:func:`essential_init`: c2w of b in a's frame with unit
        baseline, median depth, inliers, points [M,3]) or None."""
        q, p, _ = self.pair(a, b)
        return essential_init(q.numpy(), p.numpy(), self.Ks_np[a], self.Ks_np[b]) if len(q) >= 8 else None

    def initial_pose(self, i: int, edges=None) -> torch.Tensor:
        """P_i's start (cfg.track_init): 'previous' = P_{i-1} (paper); 'pnp' = PnP-RANSAC against the rendered depth
        at matched pixels of earlier frames; 'best' = the PnP pose, the essential-matrix rotation (relative to the
        previous frame) with its centre from the same 3D points, or PnP on the tracks' triangulated points, whichever
        has the lowest epipolar (Sampson) error over all of frame i's matches: the depth-free judge, since PnP on
        imperfect depth can trade rotation for translation.  How it started is kept in init_info[i]."""
        prev = min((k for k in self.active if k != i), key=lambda k: (abs(k - i), -k))  # nearest posed frame
        start = self.poses([prev])[0].detach()
        if self.cfg.track_init not in ("pnp", "best"):
            self.init_info[i] = "previous"
            return start
        self.init_info[i] = "previous (no matches)"
        X, p_all, ms = self._rendered_points(i, edges)
        if X is None:
            return start
        cands = self._pnp_start(i, X, p_all, start)
        if self.cfg.track_init == "best":
            if ms and ms[0][0] == prev:
                cands.update(self._essential_start(i, prev, start, X, p_all, ms[0]))
            if edges is None and i not in self.active:
                cands.update(self._tracks_start(i, start))
        return self._pick_start(i, cands, ms, start)

    @torch.no_grad()
    def _rendered_points(self, i: int, edges=None):
        """3D points of frame i's matches: each match's pixel in the posed frame, back-projected with the field's
        rendered depth.  -> (X [M,3], p [M,2] in frame i, [(a, q, p)] per edge) or (None, None, []) without matches."""
        Xs, ps, ms = [], [], []
        for a in self.edges_of(i, edges):
            q, p, _ = self.pair(a, i)
            if len(q) == 0:
                continue
            o, d = pixel_rays(q, self.poses([a] * len(q)), self.Ks[a])
            z = render_rays(self.field, o, d, self.box, self.near, self.far, self.cfg.n_samples,
                            self.alpha_incremental(), False)["depth"]
            Xs.append((o + z[:, None] * d).numpy())
            ps.append(p.numpy())
            ms.append((a, q, p))
        if not Xs:
            return None, None, []
        return np.concatenate(Xs), np.concatenate(ps), ms

    def _pnp_start(self, i: int, X, p, start) -> dict:
        """PnP-RANSAC of frame i on the rendered-depth points (rejected when it flips > 45 deg from ``start``)."""
        res = pnp_init(X, p, self.Ks_np[i])
        if res is None:
            self.init_info[i] = f"previous (PnP failed on {len(X)} points)"
        elif rotation_error_deg(res[0][:3, :3], start[:3, :3].numpy()) > 45:  # a flip far from the previous pose
            self.init_info[i] = "previous (PnP implausible)"
        else:
            return {"pnp": (torch.tensor(res[0], dtype=torch.float32), f"{res[1]}/{len(X)} inliers")}
        return {}

    def _essential_start(self, i: int, prev: int, start, X, p, m) -> dict:
        """The essential-matrix rotation of edge (prev, i) composed onto P_prev, its centre from the 3D points."""
        rel = essential_init(m[1].numpy(), m[2].numpy(), self.Ks_np[prev], self.Ks_np[i])  # prev -> i
        if rel is None:
            return {}
        R = start[:3, :3].double().numpy() @ rel[0][:3, :3]
        cr = centre_given_rotation(X, p, self.Ks_np[i], R)
        if cr is None:
            return {}
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R, cr[0]
        return {"essential": (torch.tensor(c2w, dtype=torch.float32), f"{cr[1]}/{len(X)} inliers")}

    def _tracks_start(self, i: int, start) -> dict:
        """Classical registration: PnP on the tracks' triangulated points seen in frame i (no rendered depth)."""
        T = self.tracks
        if T is None or not T.n:
            return {}
        o = torch.nonzero(T.frame == i)[:, 0]
        if len(o) < 6:
            return {}
        Xt = self.points.detach()[T.track[o]].double().cpu().numpy()
        rt = pnp_init(Xt, T.uv[o].double().numpy(), self.Ks_np[i])
        if rt is None or rotation_error_deg(rt[0][:3, :3], start[:3, :3].numpy()) > 45:
            return {}
        return {"tracks": (torch.tensor(rt[0], dtype=torch.float32), f"{rt[1]}/{len(o)} inliers")}

    @torch.no_grad()
    def _pick_start(self, i: int, cands: dict, ms: list, start) -> torch.Tensor:
        """The candidate with the lowest median Sampson error over frame i's matches (``start`` if none)."""
        if not cands:
            return start
        if len(cands) == 1:
            (name, (c2w, info)), = cands.items()
            self.init_info[i] = f"{name} ({info})"
            return c2w
        scores = {}
        for name, (c2w, _) in cands.items():
            d = torch.cat([sampson_px(q, p, self.poses([a])[0], c2w, self.Ks[a], self.Ks[i]) for a, q, p in ms])
            scores[name] = float(d.median())
        name = min(scores, key=scores.get)
        self.init_info[i] = f"{name} ({cands[name][1]}; median Sampson px " + \
            ", ".join(f"{k} {v:.2f}" for k, v in scores.items()) + ")"
        return cands[name][0]

    # the stages of the schedule, each a Stage (notebook 04 prints them)
    def init_stage(self) -> Stage:
        """Init: the first N_init frames' translations and the field; their rotations held fixed."""
        init = self.active
        return Stage("init", init[-1], self.cfg.beta_init, init, init, True, self.cfg.lr_pose, fix_rot=tuple(init),
                     alpha=self.alpha_incremental())

    def track_stage(self, i: int, iters: int | None = None, lr: float | None = None) -> Stage:
        """Tracking: only P_i moves, the field is frozen; the loss covers frame i's rays and its edges."""
        E = sorted(self.edges_of(i)) + [i]
        return Stage("track", i, self.cfg.beta_track if iters is None else iters, [i], E, False,
                     lr or self.cfg.lr_pose_track, photo_frames=[i], alpha=self.alpha_incremental())

    def window_stage(self, i: int) -> Stage:
        """Window BA: the last N_window registered poses and the field."""
        keys = self.keyset
        W = [k for k in self.active if k in keys][-self.cfg.n_window:]
        return Stage("window", i, self.cfg.beta_window, W, W, True, self.cfg.lr_pose, alpha=self.alpha_incremental())

    def global_stage(self, i: int) -> Stage:
        """Global BA: every registered pose so far and the field."""
        return Stage("global", i, self.cfg.beta_global, list(self.active), list(self.active), True, self.cfg.lr_pose,
                     alpha=self.alpha_incremental())

    def post_stage(self) -> Stage:
        """Post optimisation: every registered frame; learning rates decay, coarse-to-fine alpha ramps up (BARF)."""
        ramp, decay = self.post_schedules(self.alpha_incremental())
        return Stage("post", self.N - 1, self.cfg.beta_post, list(self.active), list(self.active), True,
                     self.cfg.lr_pose_post[0], ramp=ramp, decay=decay)

    def track_frame(self, i: int, iters: int | None = None, lr: float | None = None) -> dict:
        return self.run_stage(self.track_stage(i, iters, lr))

    def window_ba(self, i: int) -> dict:
        return self.run_stage(self.window_stage(i))

    def global_ba(self, i: int) -> dict:
        return self.run_stage(self.global_stage(i))

    def add_frame(self, i: int):
        """One incremental step for frame i (a held-out frame is only tracked, not trained on; a frame between
        keyframes waits for the next keyframe, :meth:`register_between`)."""
        cfg = self.cfg
        if i in self.test:
            self.pose_test_frame(i)
            self.done_frames = i + 1
            return
        if self.is_between(i):
            self.done_frames = i + 1
            return
        rec = self.register(i)
        if rec["registered"]:
            self.update_tracks(self.active)  # frame i's new tracks join once its pose is tracked
            if cfg.bounds == "auto":
                self.check_bounds(i)
            if cfg.use_window:
                self.window_ba(i)
            if cfg.use_global:
                self.global_ba(i)
            if cfg.polish_each_frame and self.uses_correspondences and cfg.tracks and cfg.polish_iters > 0:
                self.lm_ba(list(self.active), "lm")
            self.register_between(i)
            self.since_retry += 1
            if self.deferred and self.since_retry >= cfg.defer_retry_every:
                self.retry_deferred()
        else:
            self.defer(i, rec["reason"])
        self.done_frames = i + 1

    # registration that knows when it failed (beyond the paper): check, retry, defer
    def frame_check(self, i: int) -> dict:
        """Frame i's registration record right after tracking: its verified matches to posed frames and their
        median epipolar error under the current poses (:func:`frame_quality`, threshold cfg.defer_sampson_px)."""
        edges = [e for e in self.edges if i in e]
        return frame_quality(self.poses().detach(), self.Ks, self.sparse_pairs(), edges, [i],
                             self.cfg.defer_sampson_px, self.cfg.defer_min_matches)[0]

    @torch.no_grad()
    def edge_residuals(self, edges=None) -> dict:
        """Median Sampson error (px) of each edge's sparse matches under the current poses: {(a, b): px} for
        ``edges`` (default: every edge in use).  What :meth:`prune_edges` judges an edge by."""
        P, sparse, out = self.poses().detach(), self.sparse_pairs(), {}
        for a, b in (self.edges if edges is None else edges):
            if (a, b) in sparse and len(sparse[(a, b)][0]):
                q, p, _ = sparse[(a, b)]
                out[(a, b)] = float(sampson_px(q, p, P[a], P[b], self.Ks[a], self.Ks[b]).median())
        return out

    def prune_edges(self, i: int) -> list:
        """Drop frame i's edges whose sparse matches disagree with its current pose: median Sampson error above
        cfg.edge_max_sampson_px (0: never).  The edges to its neighbours in the posed order are always kept (the
        chain's own links, which tracking started from).  A match set can pass RANSAC and still belong to another
        place: repetitive texture or a symmetric scene (measured on synth_repetitive: pairs 2-17, 3-18, 4-19, half
        a turn apart, 213-309 matches each, 18-27 px off their epipolar lines under the true poses); kept, it pulls
        the pose, joins wrong tracks and fails the checks of frames whose poses are right.  The dropped edges are
        kept in ``self.rejected`` with their error (report.json lists them); one that a retry adds again and that
        then agrees (or is a neighbour link by then) leaves it.  -> the dropped edges."""
        tol = self.cfg.edge_max_sampson_px
        if tol <= 0 or i not in self.active:
            return []
        order = sorted(self.active)
        n = order.index(i)
        keep = set(order[max(n - 1, 0):n + 2])
        judged = [e for e in self.edges if i in e and not (e[0] in keep and e[1] in keep)]
        px = self.edge_residuals(judged)
        out = [e for e, d in px.items() if d > tol]
        self.rejected.update({e: round(px[e], 2) for e in out})
        if out:
            self.edges = [e for e in self.edges if e not in out]
        for e in self.edges:  # an edge dropped before (under a pose since re-tracked) that is back and agrees now
            self.rejected.pop(e, None)
        return out

    def register(self, i: int, retry: bool = False) -> dict:
        """Edges, initial pose and tracking of training frame i, then the check; the retry ladder on failure:
        rung 1 the configured edges (rung skipped on a ``retry``), rung 2 every posed frame.  With cfg.defer off,
        rung 1 only and the frame always counts as registered (the paper).  On failure frame i leaves the
        active set and its edges are dropped.  -> the check record."""
        cfg = self.cfg
        rungs = (["edges"] if not retry else []) + (["all posed frames"] if cfg.defer else [])
        rec = {"registered": False, "reason": "no posed frame to match"}
        for rung in rungs:
            self.add_edges(i, wide=rung != "edges")
            n = sum(self.n_sparse(a, i) for a in self.edges_of(i))
            if cfg.defer and n < cfg.defer_min_matches:
                rec = {"registered": False, "matches": n,
                       "reason": f"only {n} verified matches to posed frames (< {cfg.defer_min_matches}) "
                                 f"after matching against {rung}"}
                continue
            self.update_tracks(self.active)  # points of the frames posed so far: a 2D-3D start for frame i
            self.poses.set(i, self.initial_pose(i))
            if rung != "edges" or retry:
                self.init_info[i] = f"{self.init_info[i]}; retry against {rung}"
            self.active.append(i)
            if self.callback:
                self.callback({"frame": i, "stage": "start", "init": self.init_info.get(i), "iterations": 0,
                               "photo": float("nan"), "reproj": float("nan"), "seconds": 0.0}, self)
            if cfg.use_tracking:
                self.track_frame(i)
                if self.prune_edges(i):  # false match sets out: track again without their pull
                    self.update_tracks([k for k in self.active if k != i])
                    self.track_frame(i)
            if not cfg.defer:
                return {"registered": True}
            rec = self.frame_check(i)
            if rec["registered"]:
                return rec
            rec["reason"] += f" after tracking against {rung}"
            self.active.remove(i)
        self.edges = [e for e in self.edges if i not in e]
        if not cfg.defer:
            rec["registered"] = True  # nothing to match at all: the paper's chain goes on from P_{i-1}
        return rec

    # what-if experiments (notebooks 04/05): the same stages on a copy, with other settings
    def fork(self, **changes) -> "Optimiser":
        """A deep copy of this optimiser (field, poses, matches, optimiser states) with config fields changed;
        this one is left untouched."""
        import copy

        o = copy.deepcopy(self)
        o.cfg = self.cfg.replace(**changes)
        return o

    def trace_registration(self, i: int, **changes):
        """Register frame i on a fork with ``changes`` (deferral off, so the trace always ends), recording P_i when
        it is started and after every tracking iteration.  -> (the fork, c2w history [iters + 1, 4, 4] float64)."""
        o = self.fork(**{"defer": False, **changes})
        hist: list = []

        def record():
            hist.append(o.poses([i])[0].detach().double().numpy().copy())

        o.callback = lambda entry, _o: record() if entry["stage"] == "start" and entry["frame"] == i else None
        o.step_callback = lambda stage, frame, *_: record() if stage == "track" and frame == i else None
        o.register(i)
        return o, np.stack(hist)

    def defer(self, i: int, reason: str):
        """Leave frame i out of the chain for now (its pose is not a start for anyone) and log why."""
        self.deferred[i] = reason
        entry = {"frame": i, "stage": "defer", "iterations": 0, "photo": float("nan"), "reproj": float("nan"),
                 "seconds": 0.0, "reason": reason}
        self.log.append(entry)
        if self.callback:
            self.callback(entry, self)

    def retry_deferred(self):
        """Next-best view: retry the deferred frames, the one with most matches to posed frames first; each that
        passes joins the chain and global BA refines it with the rest."""
        self.since_retry = 0
        progress = True
        while self.deferred and progress:
            progress = False
            count = {k: sum(self.n_sparse(a, k) for a in self.active) for k in self.deferred}
            for k in sorted(self.deferred, key=lambda k: -count[k]):
                rec = self.register(k, retry=True)
                if not rec["registered"]:
                    self.deferred[k] = rec["reason"]
                    continue
                del self.deferred[k]
                self.log.append({"frame": k, "stage": "undefer", "iterations": 0, "photo": float("nan"),
                                 "reproj": float("nan"), "seconds": 0.0, "init": self.init_info.get(k)})
                self.update_tracks(self.active)
                if self.cfg.use_global:
                    self.global_ba(k)
                progress = True
                break  # the chain changed: count again

    # held-out frames: posed against the frozen field, never trained on
    def pose_test_frame(self, i: int, iters: int | None = None, alpha="incremental"):
        """Test-time pose optimisation of held-out frame i: PnP start (as for training frames), then only P_i
        moves under its photometric loss and its matches to training frames; the field is frozen."""
        edges = [e for e in self.test_edges if e[1] == i]
        if not edges:
            self.add_edges(i, into=self.test_edges)
            edges = [e for e in self.test_edges if e[1] == i]
        self.poses.set(i, self.initial_pose(i, edges))
        E = sorted({a for a, _ in edges}) + [i]
        return self.run_stage(Stage("track_test", i, 2 * self.cfg.beta_track if iters is None else iters, [i], E,
                                    False, self.cfg.lr_pose_track, photo_frames=[i], edges=edges,
                                    alpha=self.alpha_incremental() if alpha == "incremental" else alpha))

    def test_time_pose(self, i: int, iters: int = 100, lr: float | None = None):
        """Test-time pose optimisation for evaluation (paper supplementary): from its current pose, only P_i moves
        under frame i's photometric loss against the frozen, finished field at full frequency (no matches)."""
        return self.run_stage(Stage("test_time", i, iters, [i], [i], False, lr or self.cfg.lr_pose_track,
                                    photo_frames=[i]))

    def post_schedules(self, alpha0: float):
        """BARF-style schedules over progress u in [0, 1]: alpha ramps from alpha0 to all levels over
        cfg.c2f_post; field and pose learning rates decay exponentially between their post values."""
        cfg = self.cfg
        (f0, f1), (p0, p1) = cfg.lr_field_post, cfg.lr_pose_post
        s0, s1 = cfg.c2f_post
        L = self.field.levels

        def ramp(u):
            return alpha0 + (L - alpha0) * min(max((u - s0) / max(s1 - s0, 1e-9), 0.0), 1.0)

        def decay(u):
            return f0 * (f1 / f0) ** u, p0 * (p1 / p0) ** u

        return ramp, decay

    def post_optimise(self):
        """Post optimisation (deferred frames retried first), then the held-out frames posed against the final
        field."""
        if self.deferred:
            self.retry_deferred()
        self.update_tracks(self.active)
        self.run_stage(self.post_stage())
        if self.uses_correspondences and self.cfg.tracks and self.cfg.polish_iters > 0:
            self.register_and_polish()
        for i in self.test:  # test-time pose optimisation against the final field
            self.pose_test_frame(i, alpha=None)
        self.solve_parts()
        self.finished = True

    def solve_parts(self):
        """Beyond the paper, as incremental SfM writes several models: the parts the final verdict split off whole
        (:func:`other_parts`), each solved by the final BA on its own frames and the tracks between them
        (:meth:`lm_ba`; in the run its frames were also pulled by links to the main part, which disagree, since
        the two do not share axes) and judged again on those poses, kept with at least cfg.part_min_frames frames
        that pass; the solve runs on a copy: every pose of the run, and so the main part's verdict, stays as it
        was.  Where false match sets abound (cfg.false_match_share, as :func:`false_match_check` reckons) no split
        part is kept: on synth_repetitive at seed 1104 a part of 12 frames passed every check of its own with two
        frames 9-13 deg off, pulled by loop links to frames outside it.  Then the stretches no model holds are run
        again on their own (:meth:`rerun_stretches`, :meth:`rerun`).  -> self.parts [{"frames", "c2w" [n,4,4],
        "kind"}], largest first."""
        self.parts, cfg = [], self.cfg
        if cfg.part_min_frames <= 0 or not self.uses_correspondences:
            return
        q, edges = self.quality(final=True), self.edges + self.test_edges
        abound = false_matches_abound(len(self.rejected), len(self.edges), cfg.false_match_share)
        found = [] if abound else other_parts(self.poses().detach(), self.Ks, self.sparse_pairs(), edges, q, cfg,
                                              self.rejected, self.twoview_cache)
        P0 = self.poses().detach().clone()
        for frames in found:
            if cfg.tracks and cfg.polish_iters > 0:  # (solve_parts returned already without correspondences)
                self.lm_ba(frames, "part")
            P = self.poses().detach().clone()
            for k in frames:
                self.poses.set(k, P0[k])
            fs = set(frames)
            sub = judge_registration(P, self.Ks, self.sparse_pairs(), [e for e in edges if e[0] in fs and e[1] in fs],
                                     frames, cfg, self.rejected, True, self.twoview_cache)
            ok = sorted(r["frame"] for r in sub if r["registered"])
            if len(ok) >= cfg.part_min_frames:
                self.parts.append({"frames": ok, "c2w": P[ok].clone(), "kind": "split"})
        if found:
            self.update_tracks(self.active)
        taken = {k for p in self.parts for k in p["frames"]}
        for block in self.rerun_stretches(q, taken, abound):
            self.parts += self.rerun(block)
        self.parts.sort(key=lambda p: (-len(p["frames"]), p["frames"][0]))

    def rerun_stretches(self, q: list, taken: set, abound: bool) -> list:
        """The stretches of the sequence no model holds, to run again on their own (:meth:`rerun`): runs of
        consecutive training frames that failed the final verdict ``q`` and are in no part already kept
        (``taken``), cut at each posed frame with fewer verified matches than a registration needs
        (cfg.quality_min_matches: whatever its pose, the chain breaks there), at least max(cfg.part_min_frames,
        cfg.n_init + 1) long.  A stretch the chain never reached (deferred frames only, no pose) is always run
        again; one it posed and got wrong only where false match sets do not abound (``abound``, as for the split
        parts) and when it is not every training frame (that is the run itself, from the same start).  Measured
        on held-out synth_blurvideo at seed 1316, a probe on its run from before cfg.polish_restart_min_share, where
        none of 30 passed (the chain went wrong from its start: frames 3-5, two of them smeared, linked by 15-16
        matches): frames 6-29 run on their own register 17 at 0.40 deg (COLMAP: 5 at 0.58 deg).  -> [[frame,
        ...]]."""
        cfg = self.cfg
        need, rec, out, cur = max(cfg.part_min_frames, cfg.n_init + 1), {r["frame"]: r for r in q}, [], []
        for k in self.train + [None]:
            r = rec.get(k, {})
            if k is not None and k not in taken and not r.get("registered", False):
                if k in self.deferred or r.get("matches", 0) >= cfg.quality_min_matches:
                    cur.append(k)
                    continue
            if len(cur) >= need and cur != self.train and (not abound or all(f in self.deferred for f in cur)):
                out.append(cur)
            cur = []
        return out

    def rerun(self, block: list) -> list:
        """Beyond the paper: a stretch no model holds (:meth:`rerun_stretches`) run again as a sequence of its
        own, the whole method from its own first frames with a field of its own (its own stretches stay as they
        end).  Measured on synth_blurvideo: the chain broke where a smeared frame met a wide step, and every frame
        after it was deferred for want of matches to the posed frames, while the frames after the break match
        each other.  -> [] or one part {"frames", "c2w" [n,4,4] its own axes and scale, "kind": "rerun"} when at
        least cfg.part_min_frames of its frames, and more than its own n_init, pass its own final verdict (as a
        split part, whatever share of the stretch that is: held-out synth_blurvideo at seed 1516 ran frames 15-29
        again, and the 7 that passed, 0.24-0.70 deg off, were dropped for being fewer than half of the 15)."""
        t0, cfg = time.perf_counter(), self.cfg

        def mapped(f):
            return lambda i, j: f(block[i], block[j])

        o = make_optimiser(self.images[block].cpu().numpy(), self.Ks_np[block],
                           cfg.replace(part_min_frames=0, test_every=0), mapped(self.matcher),
                           gt_depth=None if self.gt_depth is None else self.gt_depth[block],
                           names=None if self.names is None else [self.names[k] for k in block],
                           dense_matcher=mapped(self.dense_matcher), judge_matcher=mapped(self.judge_matcher))
        o.fit()
        res = o.result()
        reg = res.registered
        kept = len(reg) >= max(cfg.part_min_frames, cfg.n_init + 1)
        entry = {"frame": block[-1], "stage": "rerun", "iterations": sum(e.get("iterations", 0) for e in o.log),
                 "photo": float("nan"), "reproj": float("nan"), "frames": [block[0], block[-1]],
                 "registered": len(reg), "kept": kept, "seconds": round(time.perf_counter() - t0, 2)}
        self.log.append(entry)
        self.stage_count += 1
        if self.callback:
            self.callback(entry, self)
        if not kept:
            return []
        return [{"frames": [block[k] for k in reg], "c2w": torch.as_tensor(res.c2w[reg]), "kind": "rerun"}]

    def register_and_polish(self) -> list:
        """The end of the schedule beyond the paper: :meth:`reregister` (with cfg.reregister), then the final BA
        (:meth:`polish`, with its field refit).  That BA can bring a frame that failed within reach of the
        registered ones (synth_repetitive's first three frames), so the pair runs again, up to
        cfg.reregister_passes times, while active frames fail the checks and until a re-registration keeps
        nothing.  -> the log entries of the re-registrations."""
        entries = []
        for p in range(self.cfg.reregister_passes if self.cfg.reregister else 1):
            if p and all(r["registered"] for r in self.quality() if r["frame"] in self.active):
                break
            if self.cfg.reregister:
                entries.append(self.reregister())
                if p and not entries[-1]["kept"]:
                    break
            self.polish()
        return entries

    def reregister(self) -> dict:
        """Beyond the paper: incremental SfM's registration run once more, at the end.  A frame can pass its check
        when it is registered and fail later, once other frames moved it (lego: frame 13 at 0.2 px when tracked,
        6.3 px at the end, and the 11 frames placed after it only through it).  Every active frame that fails the
        checks is placed again, from scratch, on the frames that pass: the next best one (most observations of
        tracks triangulated from the placed frames) by PnP-RANSAC (:func:`pnp_init`, >= cfg.reregister_min_inliers
        inliers), then a sparse BA over the placed frames (:meth:`lm_ba`, cfg.reregister_iters, cfg.reregister_rounds);
        with cfg.reregister_verify the frame must then pass :meth:`placed_check`, or both are undone (``refused``;
        it is tried again once more frames are placed), until none is left that PnP can place.  The checks then
        judge again; when they register fewer frames than before, every pose goes back to where it was.  -> the
        log entry (stage ``reregister``: the frames placed, those refused, registered before / after, kept)."""
        cfg = self.cfg
        before = [r["frame"] for r in self.quality() if r["registered"]]
        todo = sorted(k for k in self.active if k not in before)
        entry = {"frame": self.N - 1, "stage": "reregister", "iterations": 0, "photo": float("nan"),
                 "reproj": float("nan"), "seconds": 0.0, "candidates": list(todo), "placed": [], "refused": [],
                 "registered": [len(before), len(before)], "kept": False}
        if len(before) >= 2 and todo:
            t0, P0, info0 = time.perf_counter(), self.poses().detach().clone(), dict(self.init_info)
            T, placed = self.edge_tracks(), list(before)
            while todo:
                X, valid = triangulate_tracks(T, self.poses().detach(), self.Ks, placed, cfg.track_max_px,
                                              cfg.track_min_angle_deg)
                seen = {k: torch.nonzero((T.frame == k) & valid[T.track])[:, 0] for k in todo}
                k = max(todo, key=lambda j: (len(seen[j]), -j))
                todo.remove(k)
                if len(seen[k]) < cfg.reregister_min_inliers:
                    continue
                res = pnp_init(X[T.track[seen[k]]].double().numpy(), T.uv[seen[k]].double().numpy(), self.Ks_np[k])
                if res is None or res[1] < cfg.reregister_min_inliers:
                    continue
                P1 = self.poses().detach().clone()
                self.poses.set(k, torch.tensor(res[0], dtype=torch.float32))
                self.lm_ba(sorted(placed + [k]), "lm", cfg.reregister_iters, cfg.reregister_rounds)  # polish after
                if cfg.reregister_verify and not self.placed_check(k, placed):
                    for j in self.active:  # placed on false tracks: undone, tried again once more frames are placed
                        self.poses.set(j, P1[j])
                    entry["refused"].append(k)
                    continue
                self.init_info[k] = f"{self.init_info.get(k, '')}; {REREGISTERED} by PnP " \
                                    f"({res[1]}/{len(seen[k])} inliers)"
                placed.append(k)
                entry["placed"].append(k)
                todo = sorted(j for j in self.active if j not in placed)  # those PnP missed: again, on more
            after = [r["frame"] for r in self.quality() if r["registered"]]
            entry.update(registered=[len(before), len(after)], kept=len(after) > len(before),
                         seconds=round(time.perf_counter() - t0, 2))
            if not entry["kept"]:  # the checks say it did not help: back to the poses before
                for k in self.active:
                    self.poses.set(k, P0[k])
                self.init_info = info0
                self.update_tracks(self.active)
        self.log.append(entry)
        if self.callback:
            self.callback(entry, self)
        return entry

    def placed_check(self, k: int, placed: list) -> bool:
        """Is frame k, just placed by re-registration, within reach of the final BA on its matches to the
        ``placed`` frames (median epipolar error <= cfg.polish_max_sampson_px, or the strict check's
        cfg.quality_max_sampson_px when that is 0; any number of matches)?"""
        edges = [e for e in self.edges if k in e and (e[0] if e[1] == k else e[1]) in placed]
        px = self.cfg.polish_max_sampson_px or self.cfg.quality_max_sampson_px
        rec = frame_quality(self.poses().detach(), self.Ks, self.sparse_pairs(), edges, [k], px, 1)[0]
        return rec["registered"]

    def polish(self) -> dict:
        """Beyond the paper: a classical sparse bundle adjustment run to convergence (:meth:`lm_ba`) over the frames
        that pass the registration checks (with cfg.polish_max_sampson_px > 0: every frame within that median
        epipolar error and connected to the main part), from the poses post optimisation left; with
        cfg.polish_restart also from a second start (:meth:`restart_polish`), kept where its tracks' cost is clearly
        lower; then the field alone is refit (:meth:`refit_stage`) so that renders follow the polished poses.
        -> the log entry."""
        if self.cfg.polish_max_sampson_px > 0:
            edges = self.edges + self.test_edges
            recs = connected_check(frame_quality(self.poses().detach(), self.Ks, self.sparse_pairs(), edges,
                                                 sorted(self.active), self.cfg.polish_max_sampson_px,
                                                 self.cfg.quality_min_matches))
        else:
            recs = self.quality()
        frames = [r["frame"] for r in recs if r["registered"] and r["frame"] in self.active]
        P0 = self.poses().detach().clone()
        entry = self.lm_ba(frames, "polish")
        if self.cfg.polish_restart and self.cfg.polish_iters > 0 and len(frames) >= 3 and self.uses_correspondences:
            entry["restart"] = self.restart_polish(frames, P0, entry)
        if self.cfg.polish_field_iters > 0:
            self.run_stage(self.refit_stage())
        return entry

    def averaged_start(self, frames: list, P: torch.Tensor) -> torch.Tensor:
        """The final BA's second start: the rotations that best agree with every edge's own two-view rotation
        between ``frames`` (:func:`rotation_averaging` from P's, one vote per edge; weighted by their matches, lego
        at 128 px stayed in the old basin), the centres P's.  An incremental chain keeps what one start chose (lego
        at 128 px: frame 14 began 11 deg off, the frames after it inherited it, and the final BA settled in the
        minimum nearest to them, 1.7 deg off, where from the true poses it reaches a lower cost at 0.6 deg).
        [N,4,4]"""
        fs = set(frames)
        rel = {}
        for a, b in self.edges:
            if a in fs and b in fs:
                R = self.relative_rotation(a, b)
                if R is not None:
                    rel[(a, b)] = (R.double().cpu(), 1.0)  # one vote each
        fixed = self.gauge_frame if self.gauge_frame in fs else frames[0]
        R = rotation_averaging({k: P[k, :3, :3] for k in frames}, rel, fixed, self.cfg.polish_restart_deg)
        out = P.clone()
        for k in frames:
            out[k, :3, :3] = R[k].to(out)
        return out

    def restart_polish(self, frames: list, P0: torch.Tensor, first: dict) -> dict:
        """The final BA again from :meth:`averaged_start` (of the poses before it, ``P0``), with
        cfg.polish_restart_centres its centres first solved under the averaged rotations (held): rotations that
        turned by degrees do not fit the old centres, and from that mismatch the BA settles elsewhere (lego at 128
        px: 2.83 deg from the averaged start as it is, 1.23 deg and a 1.7 % lower cost with the centres solved
        first; the first solution 1.88 deg).  The two solutions are compared by :func:`track_cost` on the same
        observations with the same thresholds as the BA's (inliers within cfg.polish_inlier_sigma, Huber at
        cfg.polish_huber_sigma times the tracks' noise under the first), and the second kept only when those are at
        least cfg.polish_restart_min_share of the first's and its cost is lower by more than cfg.polish_restart_gain
        (between near-equal minima 1 deg apart, synth_dark's, the lower by 0.006 % was the worse; with the centres'
        round two development cases keep the second, 0.5-0.6 % cheaper, the other 20 the first).  -> what was
        compared (the log entry's ``restart``)."""
        cfg, T, Ks = self.cfg, self.ba_tracks(), self.Ks.cpu()
        P1 = self.poses().detach().clone()
        sigma = track_noise_px(T, P1, Ks, frames, cfg.track_max_px, cfg.track_min_angle_deg)
        delta = max(cfg.polish_huber_sigma * sigma, 0.1)
        max_px = min(max(cfg.polish_inlier_sigma * sigma, 0.5), cfg.track_max_px)  # as lm_ba's inliers
        start = self.averaged_start(frames, P0.double().cpu())
        turned = rotation_error_deg(start[frames, :3, :3].numpy(), P0[frames, :3, :3].double().cpu().numpy())
        for k in frames:
            self.poses.set(k, start[k].float())
        centres = self.lm_ba(frames, "polish_restart_centres", hold_rotations=True) if cfg.polish_restart_centres \
            else {}
        second = self.lm_ba(frames, "polish_restart")
        P2 = self.poses().detach().clone()
        _, use1, pts1 = track_cost(T, P1.cpu(), Ks, frames, delta, max_px, cfg.track_min_angle_deg)
        _, use2, pts2 = track_cost(T, P2.cpu(), Ks, frames, delta, max_px, cfg.track_min_angle_deg)
        both = use1 & use2  # the same observations for both: those of tracks valid under both pose sets
        c1 = track_cost(T, P1.cpu(), Ks, frames, delta, obs=both, points=pts1)[0]
        c2 = track_cost(T, P2.cpu(), Ks, frames, delta, obs=both, points=pts2)[0]
        share = float(both.sum()) / max(int(use1.sum()), 1)  # of the first's observations, those compared
        keep = c2 < c1 * (1.0 - cfg.polish_restart_gain) and share >= cfg.polish_restart_min_share
        if not keep:
            for k in frames:
                self.poses.set(k, P1[k])
            self.update_tracks(self.active)
        elif "rotation_sd_deg" in first:  # report.json's uncertainty: of the poses kept
            fixed = self.gauge_frame if self.gauge_frame in frames else frames[0]
            sd = pose_uncertainty(T, P2.cpu(), Ks, sorted(frames), fixed, cfg)
            first["rotation_sd_deg"] = [[k, v["rot_sd_deg"], v.get("rel_rot_sd_deg")] for k, v in sd.items()]
            first["centre_sd"] = [[k, v["rel_centre_sd"]] for k, v in sd.items() if "rel_centre_sd" in v]
        moved = rotation_error_deg(P2[frames, :3, :3].double().cpu().numpy(), P1[frames, :3, :3].double().cpu().numpy())
        return {"start_turn_deg_max": round(float(turned.max()), 3), "cost": [round(c1, 3), round(c2, 3)],
                "obs": int(both.sum()), "obs_first": int(use1.sum()), "obs_second": int(use2.sum()),
                "delta_px": round(delta, 4), "kept": "restart" if keep else "first",
                "apart_deg_max": round(float(moved.max()), 3), "apart_deg_mean": round(float(moved.mean()), 3),
                "seconds": round(second.get("seconds", 0.0) + centres.get("seconds", 0.0), 2)}

    def lm_ba(self, frames: list, name: str, iters: int | None = None, rounds: int | None = None,
              hold_rotations: bool = False) -> dict:
        """The tracks re-triangulated from ``frames`` and their poses and points solved by :func:`bundle_adjust`
        (Levenberg-Marquardt, ``iters`` or cfg.polish_iters), with the inlier and Huber thresholds in units of the
        tracks' noise (:func:`track_noise_px`); the gauge frame stays.  The points restart from the new poses.
        Repeated, each round from the last one's poses (new noise, points and inliers), up to ``rounds`` or
        cfg.polish_rounds times or until no pose turns by more than cfg.polish_tol_deg (``hold_rotations``: the
        centres and points alone, so one round).  -> the log entry (stage ``name``): the first round's cost and
        median residual before, the last round's after, and how far each round turned the poses."""
        cfg, P0, n_rounds = self.cfg, self.poses().detach(), rounds or self.cfg.polish_rounds
        T = self.ba_tracks()
        entry = {"frame": self.N - 1 if name == "polish" else max(frames), "stage": name, "iterations": 0,
                 "photo": float("nan"), "reproj": float("nan"), "seconds": 0.0}
        if len(frames) >= 2 and T.n:
            fixed = self.gauge_frame if self.gauge_frame in frames else frames[0]
            P, done = P0, []
            for _ in range(n_rounds):
                sigma = track_noise_px(T, P, self.Ks, frames, cfg.track_max_px, cfg.track_min_angle_deg)
                max_px = min(max(cfg.polish_inlier_sigma * sigma, 0.5), cfg.track_max_px)
                X, valid, inl = triangulate_tracks(T, P, self.Ks, frames, max_px, cfg.track_min_angle_deg,
                                                   return_inliers=True)
                c2w, _, info = bundle_adjust(T, valid[T.track] & inl, X, P, self.Ks, fixed, iters or cfg.polish_iters,
                                             max(cfg.polish_huber_sigma * sigma, 0.1), cfg.polish_still_deg,
                                             cfg.polish_still_steps, hold_rotations)
                turn = rotation_error_deg(c2w[frames, :3, :3].numpy(), P[frames, :3, :3].double().numpy())
                done.append({**info, "sigma_px": round(sigma, 4), "turn": float(turn.max())})
                P = c2w.float()
                if turn.max() <= cfg.polish_tol_deg:
                    break
            moved = rotation_error_deg(P[frames, :3, :3].double().numpy(), P0[frames, :3, :3].double().numpy())
            for k in frames:
                self.poses.set(k, P[k])
            last = done[-1]
            entry.update(last, iterations=sum(r["steps"] for r in done), steps=sum(r["steps"] for r in done),
                         cost=[done[0]["cost"][0], last["cost"][1]],
                         median_px=[done[0]["median_px"][0], last["median_px"][1]],
                         seconds=round(sum(r["seconds"] for r in done), 2), rounds=len(done),
                         round_turn_deg=[round(r["turn"], 4) for r in done],
                         moved_deg_max=round(float(moved.max()), 4), moved_deg_mean=round(float(moved.mean()), 4))
            entry.pop("turn")
            if name == "polish":  # how well the tracks fix each frame's rotation there (report.json)
                sd = pose_uncertainty(T, P, self.Ks, sorted(frames), fixed, cfg)
                entry["rotation_sd_deg"] = [[k, v["rot_sd_deg"], v.get("rel_rot_sd_deg")] for k, v in sd.items()]
                entry["centre_sd"] = [[k, v["rel_centre_sd"]] for k, v in sd.items() if "rel_centre_sd" in v]
        self.log.append(entry)
        self.stage_count += 1
        if self.callback:
            self.callback(entry, self)
        self.update_tracks(self.active)
        return entry

    def refit_stage(self) -> Stage:
        """After the polish: the field alone (every pose frozen) over every registered frame, at the end of post
        optimisation's field learning rate and every frequency."""
        lr = self.cfg.lr_field_post[1]
        return Stage("refit", self.N - 1, self.cfg.polish_field_iters, [], list(self.active), True, 0.0,
                     decay=lambda u: (lr, 0.0))

    def fit(self, after_frame=None):
        """The whole schedule from wherever this optimiser stands (a resumed checkpoint goes on): init, then
        :meth:`add_frame` for each frame, then :meth:`post_optimise`.  ``after_frame()`` runs after init and after
        every frame (checkpoints, progress)."""
        if self.done_frames == 0:
            if self.keyframes is None and self.uses_correspondences:  # photometric-only runs chain every frame
                self.choose_keyframes()
            self.initialise()
            self.register_between(self.done_frames)
            for i in self.test:  # held-out frames the keyframes of init passed over
                if i < self.done_frames:
                    self.pose_test_frame(i)
            if after_frame:
                after_frame()
        for i in range(self.done_frames, self.N):
            self.add_frame(i)
            if after_frame:
                after_frame()
        self.register_between(self.N)  # any left before a keyframe that failed
        self.post_optimise()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "field_opt": self.field_opt.state_dict(),
                "poses": self.poses.state_dict(), "pairs": self.pairs, "densified": dict(self.densified),
                "judge": dict(self.judge),
                "edges": self.edges, "rejected": dict(self.rejected), "active": self.active,
                "test_edges": self.test_edges, "deferred": self.deferred, "since_retry": self.since_retry,
                "done_frames": self.done_frames, "log": self.log, "stage_count": self.stage_count,
                "finished": self.finished, "gen": self.gen.get_state(), "torch_rng": torch.get_rng_state(),
                "bounds": (self.box.center, self.box.radius, self.near, self.far), "box_spacing": self.box.spacing,
                "box_contract": self.box.contract,
                "init_info": self.init_info, "keyframes": self.keyframes, "parts": self.parts,
                "config": self.cfg.to_dict()}

    def load_state_dict(self, s: dict):
        self.field.load_state_dict(s["field"])
        self.field_opt.load_state_dict(s["field_opt"])
        self.poses.load_state_dict(s["poses"])
        self.pairs, self.edges, self.active = s["pairs"], [tuple(e) for e in s["edges"]], list(s["active"])
        self.densified = dict(s.get("densified", {}))
        self.judge = dict(s.get("judge", {}))
        self.rejected = dict(s.get("rejected", {}))
        self._drawn_from = self._edge_tracks = None
        self.test_edges = [tuple(e) for e in s["test_edges"]]
        self.done_frames, self.log, self.stage_count = s["done_frames"], list(s["log"]), s["stage_count"]
        self.finished = s["finished"]
        self.init_info = dict(s.get("init_info", {}))
        self.keyframes = s.get("keyframes")  # (checkpoints before keyframes: every frame was one)
        self.parts = s.get("parts")  # (None: a checkpoint from before the parts were solved)
        if "bounds" in s:  # (checkpoints before auto bounds keep the configured ones)
            c, r, self.near, self.far = s["bounds"]
            spacing = s.get("box_spacing", self.spacing(self.init_info.get("bounds", "").startswith("object")))
            self.box = SceneBox(c, r, s.get("box_contract", self.cfg.contract), spacing=spacing)
        self.deferred, self.since_retry = dict(s.get("deferred", {})), s.get("since_retry", 0)
        self.gen.set_state(s["gen"])
        torch.set_rng_state(s["torch_rng"])

    def quality(self, final: bool = False) -> list:
        """Per-frame registration records of every processed frame (:func:`judge_registration`).  The ``final``
        verdict (the result's) also splits parts tied only by far, weak links (cfg.link_min_matches) and takes out
        re-registration's placements where false match sets abound (:func:`false_match_check`); the run's own
        decisions (re-registration, its second pass) do not, since re-registration then placed such a part again
        on the same false tracks (synth_repetitive at seed 204: 29 of 30 frames passed at 4.5 deg)."""
        frames = sorted(set(self.active) | {b for _, b in self.test_edges})
        edges = self.edges + self.test_edges
        if not self.edges:  # a photometric-only baseline (barf) matched nothing: judge it on consecutive pairs
            edges = [(a, b) for a, b in zip(frames[:-1], frames[1:])]
            for a, b in edges:
                self.pair(a, b)
        recs = judge_registration(self.poses().detach(), self.Ks, self.sparse_pairs(), edges, frames, self.cfg,
                                  self.rejected, final, self.twoview_cache)
        recs += [{"frame": int(k), "matches": int(sum(self.n_sparse(a, k) for a in self.active)), "edges": [],
                  "registered": False, "reason": f"deferred and never registered: {why}"}
                 for k, why in self.deferred.items()]
        if final:
            late = {k for k, v in self.init_info.items() if REREGISTERED in (v or "")}
            recs = false_match_check(recs, len(self.edges), self.rejected, self.cfg.false_match_share, late,
                                     self.cfg.link_min_matches, link_max_px(self.cfg), link_contest_px(self.cfg))
        for r in recs:
            r["dense_edges"] = [a if b == r["frame"] else b for a, b in sorted(self.densified) if r["frame"] in (a, b)]
            r["rejected_edges"] = [[a if b == r["frame"] else b, px] for (a, b), px in sorted(self.rejected.items())
                                   if r["frame"] in (a, b)]
        return sorted(recs, key=lambda r: r["frame"])

    def result(self) -> Result:
        c2w = exact_rotations(self.poses().detach().cpu().double().numpy())  # so every export round-trips
        c2w[sorted(self.deferred)] = np.nan  # no pose: never a guess written as if it were one
        q = self.quality(final=True)
        sd = next((e["rotation_sd_deg"] for e in reversed(self.log) if "rotation_sd_deg" in e), [])
        csd = next((dict(e["centre_sd"]) for e in reversed(self.log) if "centre_sd" in e), {})
        sd = {k: (a, b) for k, a, b in sd}
        for r in q:  # the final BA's covariance: how well the tracks fix this frame's rotation (and position)
            if r["frame"] in sd:
                r["rot_sd_deg"], r["rel_rot_sd_deg"] = sd[r["frame"]]
            if r["frame"] in csd:
                r["rel_centre_sd"] = csd[r["frame"]]
        reg = [r["frame"] for r in q if r["registered"]]
        for a, b in zip(reg[:-1], reg[1:]):
            self.pair(a, b)  # consecutive registered frames are judged on their own matches
        warn = chain_warnings(self.poses().detach(), self.Ks, self.sparse_pairs(), reg, self.cfg.warn_min_matches,
                              names=self.names, centre_sd=csd, max_centre_sd=self.cfg.warn_max_centre_sd)
        fw = field_warning(self.log, self.cfg.warn_field_ratio)
        warn += [fw] if fw else []
        parts = [(list(p["frames"]), exact_rotations(_np64(p["c2w"]))) for p in self.parts or []]
        return Result(c2w, self.field, self.log, list(self.train),
                      list(self.test), self.box, self.near, self.far, self.cfg,
                      [(a, b, len(self.pair(a, b)[0])) for a, b in self.edges], q, warn, self.keyframes, parts)


# ------------------------------------------------------------------ the baselines, in the same harness
class CFNeRF(Optimiser):
    """CF-NeRF's recipe (paper Table 1): incremental like CT-NeRF, photometric loss only, no window BA."""

    uses_correspondences = False

    def window_ba(self, i: int):
        return None


class BARF(Optimiser):
    """BARF's recipe: every training frame at once from identity, photometric only, the coarse-to-fine ramp over
    as many iterations as CT-NeRF spends; no frame is the gauge (BARF moves them all)."""

    uses_correspondences = False
    gauge_frame = None

    def fit(self, after_frame=None):
        cfg = self.cfg
        self.active = list(self.train)
        n = len(self.train)
        iters = cfg.beta_init + (n - cfg.n_init) * (cfg.beta_track + cfg.beta_window + cfg.beta_global) + cfg.beta_post
        ramp, decay = self.post_schedules(0.0)
        self.run_stage(Stage("barf", self.N - 1, iters, self.train, self.train, True, cfg.lr_pose_post[0],
                             ramp=ramp, decay=decay))
        for i in self.test:
            self.pose_test_frame(i, alpha=None)
        self.done_frames = self.N
        self.finished = True


METHODS = {"ctnerf": Optimiser, "cf-nerf": CFNeRF, "barf": BARF}  # cfg.method -> its optimiser


def make_optimiser(images, K, cfg, matcher, **kw) -> Optimiser:
    """The optimiser of cfg.method (keyword arguments as :class:`Optimiser`)."""
    return METHODS[cfg.method](images, K, cfg, matcher, **kw)


def run(images, K, cfg, matcher, *, resume_state: dict | None = None, checkpoint_fn=None, callback=None,
        gt_depth=None, progress: bool = True, names: list | None = None, dense_matcher=None,
        judge_matcher=None) -> Result:
    """The whole method: init -> for each frame: track -> window BA -> global BA -> post.

    images [N,H,W,3] in [0,1], K [3,3] or per frame [N,3,3], cfg a Config, matcher(i, j) -> (q [M,2], p [M,2],
    conf [M]); ``dense_matcher`` the same for the dense matches of weak links (default: DIS flow on ``images``),
    ``judge_matcher`` for the SIFT matches the checks judge by when cfg.matcher is 'dense' (default: SIFT on
    ``images``).
    ``checkpoint_fn(state)`` is called after every added frame and at the end; ``resume_state`` continues
    from such a state.  ``callback(entry, optimiser)`` is called after every stage.  ``gt_depth``
    [N,H,W] enables the rendered-depth diagnostic in the log (never used for training).  ``names`` label the
    frames in the result's warnings.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    n = len(images)
    train, _ = split_frames(n, cfg.test_every)
    if len(train) < cfg.n_init + 1:
        raise ValueError(f"too few frames: {n} given ({len(train)} for training after holding out every "
                         f"{cfg.test_every}th); CT-NeRF needs at least N_init + 1 = {cfg.n_init + 1} training frames")
    opt = make_optimiser(images, K, cfg, matcher, callback=callback, gt_depth=gt_depth, names=names,
                         dense_matcher=dense_matcher, judge_matcher=judge_matcher)
    if resume_state is not None:
        opt.load_state_dict(resume_state)
    if opt.finished:
        if opt.parts is None:  # finished before the other parts were solved: solve them now
            opt.solve_parts()
        return opt.result()
    from tqdm.auto import tqdm

    bar = tqdm(total=n, desc=f"{cfg.method} ({cfg.preset})", disable=not progress, initial=opt.done_frames)

    def post_stage(entry, o):
        if entry["stage"] != "start":  # 'start' announces a new frame's initial pose, before any loss
            bar.set_postfix(stage=entry["stage"], photo=f"{entry['photo']:.4f}", rp=f"{entry['reproj']:.2f}")
        if callback:
            callback(entry, o)

    def after_frame():
        bar.update(opt.done_frames - bar.n)
        if checkpoint_fn:
            checkpoint_fn(opt.state_dict())

    opt.callback = post_stage
    try:
        opt.fit(after_frame)
        bar.update(n - bar.n)
    finally:
        bar.close()  # ends its line, so an error message that follows starts on its own
    if checkpoint_fn:
        checkpoint_fn(opt.state_dict())
    return opt.result()


# =============================================================================================
# 5  Evaluation: image metrics
# =============================================================================================


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of images in [0,1]."""
    return float(-10 * torch.log10(((a - b) ** 2).mean().clamp_min(1e-12)))


def ssim(a: torch.Tensor, b: torch.Tensor) -> float:
    """SSIM (kornia, 11x11 Gaussian window) of images [H,W,3] in [0,1]."""
    from kornia.metrics import ssim as kssim

    return float(kssim(a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None], 11).mean())


def depth_error_up_to_scale(est: np.ndarray, gt: np.ndarray) -> float:
    """Median relative depth error |s z - z*| / z* of estimated depths z [N] (in the run's units) against true ones
    z* [N], after the one scale s that a run without ground truth cannot know: the median of the ratios z* / z.

    Not the ratio of the two medians (monocular depth's usual median scaling): where a view's depths fall in two
    groups, a near object and a far wall, the median pixel sits in the gap between them, and the ratio of medians
    swings with it.  On a 40-frame walk towards a wall (the suite's synth_walk_start) it read a field whose depth is
    3-4 % off, the same scale in every frame, as 26-34 % off.
    """
    est, gt = np.asarray(est, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    s = np.median(gt / np.maximum(est, 1e-9))
    return float(np.median(np.abs(est * s - gt) / gt))


def depth_error(pred: torch.Tensor, gt: torch.Tensor, mask=None) -> dict:
    """Depth quality: median and mean absolute relative error |z - z*| / z*."""
    rel = ((pred - gt).abs() / gt.clamp_min(1e-6))
    if mask is not None:
        rel = rel[mask]
    return {"abs_rel_median": float(rel.median()), "abs_rel_mean": float(rel.mean())}
