"""CT-NeRF in one module, top to bottom in the order of the notebooks.

    1 geometry      se(3) updates, pinhole projection pi / back-projection pi^-1, rays,
                    Sim(3) alignment and pose errors                      (notebook 01)
    2 rendering     positional encoding with coarse-to-fine weights, the MLP field and a fast
                    tri-plane field, inverse-depth sampling, volume rendering of rgb, z-depth
                    and opacity, the photometric loss                      (notebook 02)
    3 reprojection  sparse correspondence selection (N_m, t_m, N_s) and the reprojection
                    loss of eq. 9                                          (notebook 03)
    4 optimisation  init, tracking, window BA, global BA, post             (notebooks 04, 05)
    5 evaluation    image metrics                                          (notebook 06)

Conventions: camera-to-world 4x4 ``c2w`` in OpenCV camera axes (x right, y down,
z forward), pixel centres at +0.5, one pinhole ``K`` [3,3].  Rays are parametrised by
z-depth: a ray direction has camera-z component 1, so the ray parameter *is* the depth
along the optical axis and pi^-1(q, P, K, z(q)) is the rendered surface point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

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
    """Rays through pixels.  uv [...,2], c2w [...,4,4] -> origins [...,3], directions [...,3].

    Directions are *not* unit: their camera-z component is 1, so the point at ray parameter
    t has z-depth t.
    """
    ones = torch.ones_like(uv[..., :1])
    d_cam = torch.cat([uv, ones], -1) @ torch.linalg.inv(K.to(uv.dtype)).T  # [..., 3], z = 1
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


def align_sim3(est_c2w, gt_c2w) -> Sim3:
    """Sim(3) that best maps estimated camera centres onto ground truth (Umeyama, least squares).

    est_c2w, gt_c2w [N, 4, 4].  Centre both sets, SVD of the cross-covariance in float64,
    fix a reflection, then the optimal scale.  Rotation of the cameras is not used.
    """
    X, Y = _np64(est_c2w)[:, :3, 3], _np64(gt_c2w)[:, :3, 3]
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


def rotation_error_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees.  [..., 3, 3] x2 -> [...]."""
    tr = np.einsum("...ij,...ij->...", R1, R2)  # trace(R1 R2^T)
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))


def pose_errors(est_c2w, gt_c2w, align: bool | Sim3 = True) -> dict:
    """Pose errors after Sim(3) alignment of camera centres.

    Returns per-frame ``rot_deg`` and ``trans`` (camera-centre distance, in GT units), their
    means, ``trans_rel`` (mean centre error / GT trajectory's bounding-box diagonal), the
    ``extent`` used, and the alignment ``sim3``.
    """
    est, gt = _np64(est_c2w), _np64(gt_c2w)
    sim = align if isinstance(align, Sim3) else (align_sim3(est, gt) if align else Sim3(1.0, np.eye(3), np.zeros(3)))
    al = sim.apply_c2w(est)
    rot = rotation_error_deg(al[:, :3, :3], gt[:, :3, :3])
    tr = np.linalg.norm(al[:, :3, 3] - gt[:, :3, 3], axis=-1)
    C = gt[:, :3, 3]
    extent = float(np.linalg.norm(C.max(0) - C.min(0)))
    return {"rot_deg": rot, "trans": tr, "rot_mean": float(rot.mean()), "trans_mean": float(tr.mean()),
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
        self.res, self.pe_dir, self.density_bias = tuple(res), pe_dir, density_bias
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
                  device=None) -> torch.Tensor:
    """z-depths along each ray, evenly spaced in inverse depth ('inverse range [1, 0)') with jitter.

    near, far: floats or tensors [R].  -> t [R, S], increasing.
    """
    s = (torch.arange(n_samples, device=device, dtype=torch.float32) + 0.5)[None].expand(n_rays, n_samples)
    if stratified:
        s = s + (torch.rand(n_rays, n_samples, generator=generator, device=device) - 0.5)
    s = s / n_samples
    near = torch.as_tensor(near, dtype=torch.float32, device=device).reshape(-1, 1)
    far = torch.as_tensor(far, dtype=torch.float32, device=device).reshape(-1, 1)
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


@dataclass
class SceneBox:
    """Maps world points into the field's normalised coordinates: (x - center) / radius."""

    center: torch.Tensor  # [3]
    radius: float

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.center.to(x)) / self.radius


def render_rays(field: nn.Module, o: torch.Tensor, d: torch.Tensor, box: SceneBox, near, far, n_samples: int,
                alpha=None, stratified: bool = True, white_bg: bool = False, generator=None) -> dict:
    """Render rays o [R,3], d [R,3] (camera-z of d = 1) -> rgb [R,3], depth [R], opacity [R], weights, t."""
    t = sample_depths(len(o), n_samples, near, far, stratified, generator, o.device).to(o.dtype)  # [R, S]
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


def sample_image(img: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear colour lookup at continuous pixel coordinates (+0.5 centres).  img [H,W,C], uv [M,2] -> [M,C]."""
    H, W = img.shape[:2]
    g = torch.stack([uv[:, 0] / W * 2 - 1, uv[:, 1] / H * 2 - 1], -1)[None, None]  # align_corners=False
    out = F.grid_sample(img.permute(2, 0, 1)[None], g.to(img.dtype), mode="bilinear", padding_mode="border",
                        align_corners=False)
    return out[0, :, 0].T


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


def draw_correspondences(pairs: list, n_total: int = 256, generator=None) -> list:
    """Draw N_s = n_total / len(E) matches from each pair (with replacement when a pair has fewer).

    pairs: [(q [M,2], p [M,2], conf [M]) torch tensors] -> the same list of subsets.
    """
    if not pairs:
        return []
    n_s = max(1, n_total // len(pairs))
    out = []
    for q, p, c in pairs:
        if len(q) == 0:
            out.append((q, p, c))
            continue
        idx = torch.randint(0, len(q), (n_s,), generator=generator)
        out.append((q[idx], p[idx], c[idx]))
    return out


def reproject(q: torch.Tensor, z: torch.Tensor, c2w1: torch.Tensor, c2w2: torch.Tensor, K: torch.Tensor):
    """p' = pi(pi^-1(q, P1, K, z), P2, K): move pixels q of image 1 into image 2.  q [M,2], z [M] -> [M,2]."""
    x = backproject(q, z, c2w1, K)
    uv, _ = project(x, c2w2, K)
    return uv


def reprojection_error(p_hat: torch.Tensor, p: torch.Tensor, conf: torch.Tensor, cap: float = 0.0) -> torch.Tensor:
    """Eq. 9: mean(a * |p' - p|_1); with ``cap`` > 0 each match's error is capped at cap pixels."""
    e = (p_hat - p).abs().sum(-1)
    if cap > 0:
        e = cap * torch.tanh(e / cap)  # smooth cap: ~L1 below cap, bounded above
    return (conf * e).mean()


def reprojection_loss(field, q, p, conf, c2w1, c2w2, K, box: SceneBox, near, far, n_samples: int,
                      alpha=None, cap: float = 0.0, generator=None, stratified: bool = True):
    """L_rp for one pair: render z(q) with the current field from P1, back-project, project with P2.

    Gradients reach both poses and, through the rendered depth, the field.  -> (loss, p' [M,2], z [M]).
    """
    o, d = pixel_rays(q, c2w1, K)
    z = render_rays(field, o, d, box, near, far, n_samples, alpha, stratified=stratified,
                    generator=generator)["depth"]
    p_hat = reproject(q, z, c2w1, c2w2, K)
    return reprojection_error(p_hat, p, conf, cap), p_hat, z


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


def depth_error(pred: torch.Tensor, gt: torch.Tensor, mask=None) -> dict:
    """Depth quality: median and mean absolute relative error |z - z*| / z*."""
    rel = ((pred - gt).abs() / gt.clamp_min(1e-6))
    if mask is not None:
        rel = rel[mask]
    return {"abs_rel_median": float(rel.median()), "abs_rel_mean": float(rel.mean())}
